"""The proto's style changes (issue 13) keep the wire: every field and enum number of 0.1 means what it
meant, and a session folder written by the 0.1 server (tests/data/framelog_v0_1, made by
tests/data/make_framelog_v0_1.py with the code before the change) recovers into the same map that the
current code builds from the same frames."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest
from embodiedsplat_client import Client, encode_frame, pb
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.framelog import read_log
from google.protobuf.descriptor import FieldDescriptor
from svc_helpers import settings

DATA = Path(__file__).resolve().parents[1] / "data"
_spec = importlib.util.spec_from_file_location("make_framelog_v0_1", DATA / "make_framelog_v0_1.py")
v01 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(v01)


def test_every_number_of_0_1_keeps_its_meaning():
    enums = {
        pb.ColorImage.Encoding: {"ENCODING_UNSPECIFIED": 0, "ENCODING_JPEG": 1, "ENCODING_PNG": 2, "ENCODING_RAW_RGB8": 3},
        pb.DepthImage.Encoding: {"ENCODING_UNSPECIFIED": 0, "ENCODING_PNG16": 1, "ENCODING_RAW_U16": 2, "ENCODING_RAW_F32": 3},
        pb.FrameAck.Status: {"STATUS_UNSPECIFIED": 0, "STATUS_APPLIED": 1, "STATUS_SKIPPED": 2, "STATUS_REJECTED": 3},
        pb.SessionState: {"SESSION_STATE_UNSPECIFIED": 0, "SESSION_STATE_OPEN": 1, "SESSION_STATE_CLOSED": 2,
                          "SESSION_STATE_EVICTED": 3},
    }
    for enum, values in enums.items():
        assert {v.name: v.number for v in enum.DESCRIPTOR.values} == values, enum.DESCRIPTOR.full_name
    fields = {   # (number, type) of every 0.1 field; new fields only take new numbers
        pb.Frame: {"session_id": 1, "seq": 2, "timestamp_s": 3, "intrinsics": 4, "pose": 5, "color": 6, "depth": 7,
                   "perception": 8},
        pb.ColorImage: {"encoding": 1, "data": 2, "width": 3, "height": 4},
        pb.DepthImage: {"encoding": 1, "data": 2, "width": 3, "height": 4, "scale": 5},
        pb.Intrinsics: {"fx": 1, "fy": 2, "cx": 3, "cy": 4},
        pb.SuppliedPerception: {"instance_ids": 1, "features": 2, "num_instances": 3, "dim": 4, "embedding_space": 5},
        pb.SessionInfo: {"session_id": 1, "name": 2, "state": 3, "frames_received": 4, "frames_processed": 5,
                         "keyframes": 6, "num_gaussians": 7, "codebook_size": 8, "last_seq": 9, "queue_depth": 10,
                         "last_error": 11, "embedding_space": 12},
    }
    for message, numbers in fields.items():
        got = {f.name: f.number for f in message.DESCRIPTOR.fields if f.number in numbers.values()}
        assert got == numbers, message.DESCRIPTOR.full_name
    assert pb.Frame.DESCRIPTOR.fields_by_name["timestamp_s"].type == FieldDescriptor.TYPE_DOUBLE   # renamed only
    assert pb.SessionInfo.DESCRIPTOR.fields_by_name["state"].type == FieldDescriptor.TYPE_STRING   # kept, deprecated


def test_the_0_1_log_records_parse_with_the_new_names():
    replay = read_log(DATA / "framelog_v0_1" / "log", -1, 64 << 20, repair=False)
    assert [seq for seq, _ in replay.records] == list(range(0, 20, 2)) and replay.ok and not replay.dropped
    for i, (seq, raw) in enumerate(replay.records):
        msg = pb.Frame.FromString(raw)
        assert msg.seq == seq and msg.timestamp_s == 0.5 * i          # field 3: seconds, as written
        assert msg.color.encoding == (pb.ColorImage.ENCODING_JPEG, pb.ColorImage.ENCODING_PNG,
                                      pb.ColorImage.ENCODING_RAW_RGB8)[i % 3]
        assert msg.depth.encoding == (pb.DepthImage.ENCODING_PNG16, pb.DepthImage.ENCODING_RAW_U16,
                                      pb.DepthImage.ENCODING_RAW_F32)[i % 3]


def _hits(session, dim: int) -> list[tuple]:
    """Every (rounded xyz, score) the map answers for each basis embedding, order-independent."""
    out = []
    for k in range(dim):
        r = session.query(embedding=np.eye(dim, dtype=np.float32)[k], top_k=50, boxes=0)
        for res in r["queries"]:
            out += sorted((tuple(np.round(h["xyz"], 4)), round(h["score"], 4)) for h in res["top"])
    return out


def test_a_session_logged_by_0_1_recovers_into_the_map_the_current_code_builds(tmp_path):
    st = settings(tmp_path)
    shutil.copytree(DATA / "framelog_v0_1", st.snapshot_dir / v01.SESSION)
    with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url) as c:
        info = httpx.get(f"{svc.http_url}/v1/sessions/{v01.SESSION}").json()
        rec = info["recovery"]
        assert (rec["snapshot"], rec["replayed"], rec["replay_rejected"], rec["dropped"]) == (None, 10, 0, []), rec
        assert (info["frames_processed"], info["frames_rejected"], info["last_seq"]) == (10, 0, 18), info
        assert info["num_gaussians"] > 0
        old = c.session(v01.SESSION)
        # the same frames encoded by today's client, streamed into a new session
        fresh = c.create_session("fresh")
        frames = v01.frames(encode_frame)
        for f in frames:
            f.session_id = "fresh"
        acks = fresh.stream(frames).acks
        assert [a.status for a in acks].count(pb.FrameAck.STATUS_REJECTED) == 0
        assert sum(a.keyframe for a in acks) == info["keyframes"]
        now = httpx.get(f"{svc.http_url}/v1/sessions/fresh").json()
        assert (now["num_gaussians"], now["codebook_size"]) == (info["num_gaussians"], info["codebook_size"])
        hits = _hits(old, v01.D)
        assert len(hits) >= 50 and hits == _hits(fresh, v01.D)
        # and the gRPC view of the restored session carries the new fields
        gi = old.info()
        assert gi.session_state == pb.SESSION_STATE_OPEN and gi.state == "open"
        assert (gi.frames_rejected, gi.memory_bytes) == (0, info["memory_bytes"]) and gi.memory_bytes > 0
        assert gi.created_unix_s == pytest.approx(info["created"])
