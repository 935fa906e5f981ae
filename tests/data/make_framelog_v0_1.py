"""Writes tests/data/framelog_v0_1/: the folder of one session as the server wrote it before the proto's enum
values were prefixed (commit 858b484: ``JPEG``, ``PNG16``, ... ``APPLIED``; ``Frame.timestamp``): its
session.json and frame log, no snapshot, so a restart replays every record. Run it with that code:

    git archive 858b484 | tar -x -C /tmp/old
    PYTHONPATH=/tmp/old/src:/tmp/old/server:/tmp/old/client/src python tests/data/make_framelog_v0_1.py tests/data

``frames(encode_frame)`` is also what tests/service/test_proto_compat.py encodes with the current code.
"""
import io
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

SESSION, SPACE, D, SIZE = "v01", "test-basis", 8, 16


def _png(arr) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def _jpeg(arr) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def frames(encode_frame) -> list:
    """10 wire frames of a wall 1.4-1.8 m away seen from a sliding camera, every colour and depth encoding
    (JPEG, PNG, raw RGB8; 16-bit PNG, raw uint16, raw float32), supplied perception (two instances)."""
    out = []
    for seq in range(10):
        rng = np.random.default_rng(seq)
        rgb = rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8)
        depth_m = np.full((SIZE, SIZE), 1.4 + 0.04 * seq, np.float32)
        color = (_jpeg(rgb), _png(rgb), rgb)[seq % 3]
        depth = (_png((depth_m * 1000).astype(np.uint16)), (depth_m * 1000).astype(np.uint16), depth_m)[seq % 3]
        ids = np.zeros((SIZE, SIZE), np.int32)
        ids[:, SIZE // 2:] = 1
        pose = np.eye(4)
        pose[0, 3] = 0.05 * seq
        out.append(encode_frame(
            seq=2 * seq, session_id=SESSION, timestamp=0.5 * seq, pose=pose, intrinsics=(20.0, 20.0, 8.0, 8.0),
            color=color, depth=depth, depth_scale=(0.0, 1000.0, 1.0)[seq % 3], instance_ids=ids,
            instance_features=np.eye(D, dtype=np.float32)[[seq % D, (seq + 3) % D]], embedding_space=SPACE))
    return out


def main(out_root: str) -> None:
    from embodiedsplat_client import Client, encode_frame
    from embodiedsplat_server.app import ServiceThread
    from embodiedsplat_server.settings import Settings

    with tempfile.TemporaryDirectory() as tmp:
        st = Settings(grpc_host="127.0.0.1", grpc_port=0, http_host="127.0.0.1", http_port=0, data_dir=tmp,
                      perception="supplied", log_level="warning", snapshot_on_shutdown=False)
        with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url) as c:
            s = c.create_session(SESSION)
            acks = s.stream(frames(encode_frame)).acks
            assert [a.status for a in acks].count(3) == 0, acks   # 3 = REJECTED in every version
            print("acks", [a.status for a in acks], "gaussians", acks[-1].num_gaussians)
        dest = Path(out_root) / "framelog_v0_1"
        shutil.rmtree(dest, ignore_errors=True)
        shutil.copytree(Path(st.snapshot_dir) / SESSION, dest)
        assert not list(dest.glob("*.snap")), "expected no snapshot: recovery must replay the log"
        print(sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file()))


if __name__ == "__main__":
    main(sys.argv[1])
