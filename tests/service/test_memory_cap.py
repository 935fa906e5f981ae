"""The per-session memory cap (--session-memory-mb): frames beyond it are refused with RESOURCE_EXHAUSTED."""

from __future__ import annotations

import functools

import grpc
import numpy as np
import pytest
from embodiedsplat_client import Client, iter_dataset, pb
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.codec import decode_frame
from embodiedsplat_server.grpc_service import frame_ack
from embodiedsplat_server.sessions import FrameStatus
from svc_helpers import D, settings, with_perception

CAP_MB = 1.0   # one 7-Scenes keyframe makes a map of several MiB
QUEUE = 2


@pytest.fixture(scope="module")
def capped(tmp_path_factory):
    st = settings(tmp_path_factory.mktemp("cap"), session_memory_mb=CAP_MB, queue_size=QUEUE,
                  snapshot_on_shutdown=False)
    with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url) as c:
        yield svc, c


def test_frames_beyond_the_cap_are_refused(capped, redkitchen_dir):
    svc, c = capped
    frames = list(with_perception(iter_dataset(redkitchen_dir, limit=12)))
    s = c.create_session()
    with pytest.raises(grpc.RpcError) as e:
        s.stream(frames, max_in_flight=64)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "memory cap" in e.value.details() and "--session-memory-mb" in e.value.details()
    info = s.stats()
    cap = int(CAP_MB * 2**20)
    assert info["memory_cap_bytes"] == cap and info["memory_capped"] is True
    assert info["memory_bytes"] > cap
    # the map memory is the engine's own accounting
    mem = svc.manager.get(s.id).mapper.stats()["memory"]
    assert info["memory_bytes"] == mem["geometry_bytes"] + mem["semantic_bytes"]
    # every accepted frame was answered; only the first one grew the map, the queued ones were refused
    assert info["frames_processed"] == info["frames_received"] <= 1 + QUEUE + 1
    assert info["frames_rejected"] == info["frames_received"] - 1
    assert "memory cap" in info["last_error"]
    assert info["num_gaussians"] > 0
    # the unary path says the same, and the session still answers reads
    with pytest.raises(grpc.RpcError) as e:
        s.add_frame(frames[-1])
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert s.query(embedding=np.eye(D)[0].tolist(), top_k=3)["queries"][0]["top"]
    assert s.stats()["frames_received"] == info["frames_received"]


def test_acks_of_queued_frames_carry_resource_exhausted(capped, redkitchen_dir):
    """Frames already queued when the cap is reached are acknowledged REJECTED, code RESOURCE_EXHAUSTED."""
    svc, c = capped
    frames = list(with_perception(iter_dataset(redkitchen_dir, limit=3)))
    s = c.create_session()
    stub_acks = []
    for f in frames:
        try:
            stub_acks.append(s.add_frame(f))
        except grpc.RpcError as exc:
            stub_acks.append(exc)
    assert stub_acks[0].status == pb.FrameAck.STATUS_APPLIED
    for later in stub_acks[1:]:
        assert isinstance(later, grpc.RpcError) and later.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    # streamed: the worker-side check answers frames queued behind the one that crossed the cap
    session = svc.manager.get(s.id)
    done = []
    session_frames = list(with_perception(iter_dataset(redkitchen_dir, start=3, limit=2)))
    for f in session_frames:             # bypasses the admission check, as a frame queued earlier
        session.accept(f.seq, functools.partial(decode_frame, f), done.append)
    assert session.wait_idle(60)
    assert [a.status for a in done] == [FrameStatus.REJECTED] * 2
    assert all(a.code == "RESOURCE_EXHAUSTED" and a.field == "session_memory_mb" for a in done)
    # and on the wire
    ack = frame_ack(done[0])
    assert ack.status == pb.FrameAck.STATUS_REJECTED and ack.code == grpc.StatusCode.RESOURCE_EXHAUSTED.value[0]
    assert session.counters.frames_processed == 1 + 2   # the unary frames refused at admission never counted


def test_no_cap_by_default(server, client, redkitchen_dir):
    s = client.create_session()
    s.stream(with_perception(iter_dataset(redkitchen_dir, limit=3)))
    info = s.stats()
    assert info["memory_cap_bytes"] == 0 and info["memory_capped"] is False and info["frames_rejected"] == 0
