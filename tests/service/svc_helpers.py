"""Helpers of the service tests: settings for loopback servers on random ports, supplied perception."""

from __future__ import annotations

import numpy as np
from embodiedsplat_client import pb
from embodiedsplat_server.settings import Settings

D = 8
SPACE = "test-basis"


def quadrant_perception(seq: int, H: int = 480, W: int = 640):
    """Synthetic supplied perception: 4 instances (image quadrants), basis features e_k rotating with seq."""
    ids = np.zeros((H, W), np.int32)
    ids[:, W // 2:] = 1
    ids[H // 2:, :] += 2
    ids[:8, :8] = -1
    feats = np.eye(D, dtype=np.float32)[[(seq // 20 + k) % D for k in range(4)]]
    return ids, feats


def with_perception(frames):
    for f in frames:
        ids, feats = quadrant_perception(f.seq)
        f.perception.CopyFrom(pb.SuppliedPerception(
            instance_ids=ids.tobytes(), features=feats.tobytes(), num_instances=4, dim=D, embedding_space=SPACE,
        ))
        yield f


def settings(tmp_path, **kw) -> Settings:
    base = dict(grpc_host="127.0.0.1", grpc_port=0, http_host="127.0.0.1", http_port=0, data_dir=tmp_path,
                perception="supplied", log_level="warning", drain_timeout_s=60)
    return Settings(**(base | kw))


def small_frame(seq: int, pose=None, K=(20.0, 20.0, 8.0, 8.0), feature: int = 0, size: int = 16) -> pb.Frame:
    """A size x size wire frame 1.5 m from a flat wall, one supplied instance with feature e_feature."""
    from embodiedsplat_client import encode_frame

    rng = np.random.default_rng(seq)
    rgb = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
    depth = np.full((size, size), 1500, np.uint16)
    return encode_frame(seq=seq, pose=np.eye(4) if pose is None else pose, intrinsics=K, color=rgb, depth=depth,
                        instance_ids=np.zeros((size, size), np.int32),
                        instance_features=np.eye(D, dtype=np.float32)[feature:feature + 1], embedding_space=SPACE)
