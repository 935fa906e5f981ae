"""Ingest decodes only keyframes: the keyframe test runs on the pose from the frame's header, and a frame
it skips is never decoded (issue 15). The map is the same as with every frame decoded."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from embodiedsplat_client import Client, iter_dataset, pb
from embodiedsplat_server import grpc_service
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.codec import decode_frame, frame_pose
from embodiedsplat_server.mappers import NoopDecodeAllMapper, NoopMapper, SkipsByPose
from embodiedsplat_server.sessions import FrameStatus, SessionManager
from svc_helpers import settings, with_perception

from embodiedsplat import MapConfig, OnlineMapper
from embodiedsplat.errors import StateError


class CountingDecoder:
    """``decode_frame`` that counts its calls per sequence number (thread-safe: it runs in the pool)."""

    def __init__(self):
        self.seqs: list[int] = []
        self.lock = threading.Lock()

    def __call__(self, msg, *args, **kw):
        with self.lock:
            self.seqs.append(int(msg.seq))
        return decode_frame(msg, *args, **kw)


def _run(session, msgs, with_pose: bool, decoder: CountingDecoder):
    """Accept wire frames as the gRPC layer does (a decoder per frame, the header's pose when ``with_pose``)."""
    results, done = [], threading.Event()

    def on_done(r):
        results.append(r)
        if len(results) == len(msgs):
            done.set()

    for m in msgs:
        session.accept(m.seq, lambda m=m: decoder(m), on_done, pose=frame_pose(m) if with_pose else None)
    assert done.wait(120)
    return sorted(results, key=lambda r: r.seq)


def _state_equal(a: dict, b: dict) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_state_equal(a[k], b[k]) for k in a if k != "totals_ms")
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_state_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _kitchen(redkitchen_dir, n: int):
    return list(with_perception(iter_dataset(redkitchen_dir, limit=n)))


def test_skipped_frames_are_never_decoded_and_the_map_is_the_same(tmp_path, redkitchen_dir):
    msgs = _kitchen(redkitchen_dir, 60)
    # a keyframe whose JPEG is cut short: refused, so the run-ahead guess (a keyframe) is wrong and the
    # frames after it are guessed against the wrong last keyframe until the session resynchronises
    bad = pb.Frame()
    bad.CopyFrom(msgs[30])
    pose = list(bad.pose)
    pose[3] += 1.0
    del bad.pose[:]
    bad.pose.extend(pose)
    bad.color.data = bad.color.data[: len(bad.color.data) // 3]
    msgs.insert(31, bad)
    for i, m in enumerate(msgs):
        m.seq = i
    manager = SessionManager(settings(tmp_path), lambda: OnlineMapper(MapConfig()))
    try:
        runs = {}
        for with_pose in (True, False):
            dec = CountingDecoder()
            s = manager.create(f"skip-{with_pose}")
            res = _run(s, msgs, with_pose, dec)
            s.wait_idle(60)
            runs[with_pose] = (res, dec.seqs, s.mapper)
        (res_skip, dec_skip, m_skip), (res_all, dec_all, m_all) = runs[True], runs[False]
        assert sorted(dec_all) == list(range(len(msgs)))          # without poses: every frame decoded
        # the same answer per frame and the same map, tensor for tensor
        assert [(r.seq, r.status, r.field) for r in res_skip] == [(r.seq, r.status, r.field) for r in res_all]
        assert _state_equal(m_skip.state_dict(), m_all.state_dict())
        keyframes = {r.seq for r in res_skip if r.status is FrameStatus.APPLIED}
        skipped = {r.seq for r in res_skip if r.status is FrameStatus.SKIPPED}
        refused = {r.seq for r in res_skip if r.status is FrameStatus.REJECTED}
        assert refused == {31} and 3 <= len(keyframes) < len(msgs) // 3 and len(skipped) > len(msgs) // 2
        # with poses: the keyframes and the refused keyframe decoded, once each; skipped frames decoded
        # (wrong run-ahead guesses of a keyframe) only after the refused one, and few (this run queues all
        # frames before the worker sees the refusal; a gRPC stream queues --queue-size)
        assert keyframes | refused <= set(dec_skip) and len(dec_skip) == len(set(dec_skip))
        wasted = set(dec_skip) - keyframes - refused
        assert wasted <= skipped and min(wasted, default=99) > 31 and len(wasted) <= 5, sorted(wasted)
        assert m_skip.stats()["skipped"] == m_all.stats()["skipped"] == len(skipped)
    finally:
        manager.shutdown()


def test_a_corrupt_frame_that_the_keyframe_test_skips_is_skipped_undecoded(tmp_path, redkitchen_dir, monkeypatch):
    dec = CountingDecoder()
    monkeypatch.setattr(grpc_service, "decode_frame", dec)
    msgs = _kitchen(redkitchen_dir, 3)
    msgs[1].color.data = b"\xff\xd8 not a JPEG"   # next to frame 0: the keyframe test skips it
    with ServiceThread(settings(tmp_path)) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session()
        acks = s.stream(msgs).acks
        assert [a.status for a in acks] == [pb.FrameAck.STATUS_APPLIED, pb.FrameAck.STATUS_SKIPPED, pb.FrameAck.STATUS_SKIPPED]
        assert dec.seqs == [0]
        stats = s.stats()
        assert stats["frames_processed"] == 3 and stats["frames_rejected"] == 0 and stats["keyframes"] == 1


def test_a_frame_without_a_valid_header_pose_is_decoded_and_refused_as_before(tmp_path, redkitchen_dir):
    msgs = _kitchen(redkitchen_dir, 2)
    pose = list(msgs[1].pose)
    pose[0] = float("nan")
    del msgs[1].pose[:]
    msgs[1].pose.extend(pose)
    assert frame_pose(msgs[1]) is None and frame_pose(msgs[0]) is not None
    torch.testing.assert_close(frame_pose(msgs[0]), decode_frame(msgs[0]).pose, rtol=0, atol=0)
    with ServiceThread(settings(tmp_path)) as svc, Client(svc.grpc_target, svc.http_url) as c:
        acks = c.create_session().stream(msgs).acks
        assert acks[1].status == pb.FrameAck.STATUS_REJECTED and acks[1].field == "pose"


def test_skip_frame_is_add_frame_of_a_skipped_frame_without_images(redkitchen_dir):
    from embodiedsplat.datasets import SevenScenesDataset

    ds = SevenScenesDataset(redkitchen_dir)
    a, b = OnlineMapper(MapConfig()), OnlineMapper(MapConfig())
    for i in range(0, 40, 2):
        f = ds[i]
        if b.keyframe_due(f.pose):
            ra, rb = a.add_frame(f), b.add_frame(f)
        else:
            ra, rb = a.add_frame(f), b.skip_frame(f.pose.numpy())
            assert rb.keyframe is False and rb.pose_distance == ra.pose_distance
        assert ra.keyframe == rb.keyframe
    assert _state_equal(a.state_dict(), b.state_dict())
    assert a.stats()["skipped"] == b.stats()["skipped"] > 5
    with pytest.raises(StateError, match="keyframe"):   # far away: a keyframe, which needs its images
        pose = ds[0].pose.clone()
        pose[0, 3] += 5.0
        b.skip_frame(pose)
    sel = b.keyframe_predictor()   # a copy: stepping it leaves the map's test alone
    sel.commit(pose, True)
    assert b.keyframe_due(pose) and not sel.is_keyframe(pose)


def test_noop_mappers_with_and_without_the_keyframe_test():
    assert isinstance(NoopMapper(), SkipsByPose) and not isinstance(NoopDecodeAllMapper(), SkipsByPose)
    m = NoopMapper()
    pose = np.eye(4)
    assert m.keyframe_due(torch.from_numpy(pose))
    sel = m.keyframe_predictor()
    sel.commit(torch.from_numpy(pose), True)
    assert not sel.is_keyframe(torch.from_numpy(pose)) and m.keyframe_due(torch.from_numpy(pose))
