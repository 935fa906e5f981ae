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
    # the cap compares what the map holds (buffers at capacity, keyframe grids), not only its live rows
    assert info["resident_bytes"] == svc.manager.get(s.id).mapper.resident_bytes() > info["memory_bytes"]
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


def test_the_cap_counts_the_query_view(tmp_path):
    """--session-memory-mb caps what the session holds: the map and, while it is queried, the query view's
    copy of it. Two sessions with the same map under a cap between the map and the map + view: the queried
    one refuses its next frame, the other one takes it."""
    from svc_helpers import small_frame

    far = np.eye(4)
    far[0, 3] = 5.0   # a second keyframe
    frames = [small_frame(0), small_frame(1, pose=far)]
    with ServiceThread(settings(tmp_path / "probe", snapshot_on_shutdown=False)) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session()
        s.stream(frames[:1])
        s.query(embedding=np.eye(D)[0].tolist(), top_k=3)
        info = s.stats()
        map_bytes, view_bytes = info["resident_bytes"], info["query_view_bytes"]   # what the map holds
        assert map_bytes >= info["memory_bytes"] > 0 and view_bytes > 0 and info["memory_capped"] is False
    cap_mb = (map_bytes + view_bytes / 2) / 2**20   # over the map alone, under the map and its view
    st = settings(tmp_path / "capped", session_memory_mb=cap_mb, snapshot_on_shutdown=False)
    with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url) as c:
        queried, idle = c.create_session(), c.create_session()
        for s in (queried, idle):
            s.stream(frames[:1])
        queried.query(embedding=np.eye(D)[0].tolist(), top_k=3)
        q_info, i_info = queried.stats(), idle.stats()
        assert q_info["resident_bytes"] == i_info["resident_bytes"] == map_bytes
        assert q_info["memory_bytes"] == i_info["memory_bytes"]
        assert q_info["query_view_bytes"] == view_bytes and i_info["query_view_bytes"] == 0
        assert q_info["memory_capped"] is True and i_info["memory_capped"] is False
        with pytest.raises(grpc.RpcError) as e:
            queried.add_frame(frames[1])
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "query view" in e.value.details() and "--session-memory-mb" in e.value.details()
        assert idle.add_frame(frames[1]).status == pb.FrameAck.STATUS_APPLIED
        # the queried session still answers queries
        assert queried.query(embedding=np.eye(D)[0].tolist(), top_k=3)["queries"][0]["top"]
