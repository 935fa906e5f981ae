"""A frame that the keyframe test skips is logged as its header only (the message without its image and
perception bytes), and recovery runs the keyframe test on a record's header pose before it decodes
anything, as the live session does (issue 15: a 7-Scenes frame with supplied perception is 1.37 MB, and
writing it for every skipped frame capped mapped ingest at the disk's speed)."""

from __future__ import annotations

import shutil

import pytest
from durability_helpers import state_diff
from embodiedsplat_client import Client, iter_dataset, pb
from embodiedsplat_server import app as app_module
from embodiedsplat_server import grpc_service
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.codec import decode_frame, frame_pose, header_record, record_pose
from embodiedsplat_server.framelog import read_log
from svc_helpers import settings, with_perception

from embodiedsplat import FrameError

SID = "headers"


@pytest.fixture(scope="module")
def frames(redkitchen_dir):
    """40 7-Scenes frames as stored (JPEG + PNG16) with supplied perception: most are skipped."""
    return list(with_perception(iter_dataset(redkitchen_dir, limit=40)))


def _stream(data_dir, frames, headers: bool = True):
    """Stream ``frames`` into a new session (``--log-skipped-headers`` on unless ``headers`` is False); returns
    (acks, live state, live info, the crash-time copy)."""
    st = settings(data_dir / "a", snapshot_every_s=0, snapshot_every_keyframes=0, log_skipped_headers=headers)
    with ServiceThread(st) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session(SID)
        acks = s.stream(frames).acks
        assert len(acks) == len(frames) and all(a.durable for a in acks)
        live = svc.manager.get(SID)
        state, info = live.mapper.state_dict(), live.info()
        shutil.copytree(data_dir / "a", data_dir / "b")   # every acked record is written: what kill -9 leaves
    return acks, state, info


def _restore(data_dir):
    with ServiceThread(settings(data_dir / "b", snapshot_on_shutdown=False, log_skipped_headers=True)) as svc:
        s = svc.manager.get(SID)
        return s.mapper.state_dict(), s.info()


def test_header_record_keeps_the_pose_and_nothing_to_decode(frames):
    msg = pb.Frame()
    msg.CopyFrom(frames[3])
    msg.session_id = SID
    head = pb.Frame.FromString(header_record(msg))
    assert len(head.SerializeToString()) < 400 < len(msg.SerializeToString()) // 10
    assert (head.seq, head.session_id, head.timestamp_s, list(head.pose)) == \
        (msg.seq, SID, msg.timestamp_s, list(msg.pose))
    assert head.intrinsics == msg.intrinsics
    assert (head.color.encoding, head.depth.encoding, head.depth.scale) == \
        (msg.color.encoding, msg.depth.encoding, msg.depth.scale)
    assert (head.perception.num_instances, head.perception.dim, head.perception.embedding_space) == \
        (msg.perception.num_instances, msg.perception.dim, msg.perception.embedding_space)
    assert head.color.data == head.depth.data == head.perception.instance_ids == head.perception.features == b""
    assert frame_pose(head).equal(frame_pose(msg))
    assert record_pose(head.SerializeToString()).equal(frame_pose(msg))
    assert record_pose(b"\xff\xff not a frame") is None
    with pytest.raises(FrameError) as err:   # a header is never taken for a frame: decoding it names the field
        decode_frame(head)
    assert err.value.field == "color.data"


def test_skipped_frames_leave_their_header_in_the_log_and_replay_gives_the_same_map(tmp_path, frames):
    acks, live, live_info = _stream(tmp_path, frames)
    skipped = {a.seq for a in acks if a.status == pb.FrameAck.STATUS_SKIPPED}
    keyframes = {a.seq for a in acks if a.status == pb.FrameAck.STATUS_APPLIED}
    assert len(skipped) >= 20 and len(keyframes) >= 2 and len(skipped) + len(keyframes) == len(frames)
    replay = read_log(tmp_path / "a" / "sessions" / SID / "log", -1, 1 << 26)
    assert [s for s, _ in replay.records] == list(range(len(frames)))
    for seq, payload in replay.records:
        sent = pb.Frame()
        sent.CopyFrom(frames[seq])
        sent.session_id = SID
        got = pb.Frame.FromString(payload)
        if seq in keyframes:   # a keyframe's record is the frame as sent
            assert got == sent
        else:                  # a skipped frame's is its header
            assert got.color.data == got.depth.data == got.perception.instance_ids == b""
            assert got == pb.Frame.FromString(header_record(sent)) and len(payload) < 400
    state, info = _restore(tmp_path)
    assert state_diff(live, state) == []
    assert info["recovery"]["replayed"] == len(frames) and info["recovery"]["replay_rejected"] == 0
    for key in ("last_seq", "keyframes", "frames_received", "frames_processed", "frames_rejected"):
        assert info[key] == live_info[key], key


def test_recovery_decodes_only_the_frames_the_keyframe_test_keeps(tmp_path, frames, monkeypatch):
    # a log written before header records (every frame in full): recovery still skips on the header pose
    monkeypatch.setattr(grpc_service, "header_record", lambda msg: msg.SerializeToString())
    acks, live, live_info = _stream(tmp_path, frames)
    keyframes = [a.seq for a in acks if a.status == pb.FrameAck.STATUS_APPLIED]
    replay = read_log(tmp_path / "a" / "sessions" / SID / "log", -1, 1 << 26)
    assert all(len(p) > 1000 for _, p in replay.records)   # full records
    decoded = []

    def counting(data, *args, **kw):
        decoded.append(pb.Frame.FromString(data).seq)
        return decode_frame(pb.Frame.FromString(data), *args, **kw)

    monkeypatch.setattr(app_module, "decode_record", counting)
    state, info = _restore(tmp_path)
    assert decoded == keyframes
    assert state_diff(live, state) == [] and info["keyframes"] == live_info["keyframes"]


def test_loop_post_runs_unwoken_callbacks_with_the_next_wake_up_in_order():
    """The worker's slot releases while its queue is half full do not wake the event loop: they run with
    the next callback that does (the frame's ack), in the order they were posted."""
    import asyncio
    import threading

    from embodiedsplat_server.grpc_service import LoopPost

    async def main():
        loop = asyncio.get_running_loop()
        post, ran, woke = LoopPost(loop).post, [], asyncio.Event()

        def worker():
            post(ran.append, "release 1", wake=False)
            post(ran.append, "release 2", wake=False)

        t = threading.Thread(target=worker)
        t.start()
        t.join()
        await asyncio.sleep(0.05)
        assert ran == []                       # queued, the loop not woken
        threading.Thread(target=lambda: post(lambda: (ran.append("ack"), woke.set()))).start()
        await asyncio.wait_for(woke.wait(), 10)
        assert ran == ["release 1", "release 2", "ack"]

    asyncio.run(main())


def test_by_default_every_frame_is_logged_as_received(tmp_path, frames):
    acks, _, _ = _stream(tmp_path, frames[:12], headers=False)
    replay = read_log(tmp_path / "a" / "sessions" / SID / "log", -1, 1 << 26)
    assert [s for s, _ in replay.records] == list(range(12))
    for seq, payload in replay.records:
        sent = pb.Frame()
        sent.CopyFrom(frames[seq])
        sent.session_id = SID
        assert pb.Frame.FromString(payload) == sent   # skipped or not: the frame as sent
    assert any(a.status == pb.FrameAck.STATUS_SKIPPED for a in acks)
