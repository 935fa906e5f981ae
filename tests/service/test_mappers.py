"""The Mapper protocol (what the service calls on a map) and the session domain's plain frames and results."""

from __future__ import annotations

import inspect
import threading

import numpy as np
import pytest
import torch
from embodiedsplat_client import Client
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.errors import FrameTooLarge, ServiceError
from embodiedsplat_server.mappers import FrameOutcome, Mapper, NoopMapper, NoopMapperFactory
from embodiedsplat_server.sessions import FrameResult, FrameStatus, SessionManager
from svc_helpers import D, settings

from embodiedsplat import Frame, FrameError, Intrinsics, MapConfig, OnlineMapper

MEMBERS = ("revision", "feature_dim", "__len__", "add_frame", "gaussians", "query", "classify", "stats", "state_dict")


def _frame(seed: int, H: int = 24, W: int = 32, perception: bool = True) -> Frame:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = rng.uniform(1.0, 2.0, (H, W)).astype(np.float32)
    ids = feats = space = None
    if perception:
        ids = (np.arange(H * W).reshape(H, W) % 3).astype(np.int64)
        feats, space = rng.normal(size=(3, D)).astype(np.float32), "test-basis"
    return Frame(rgb, depth, Intrinsics(30.0, 30.0, W / 2, H / 2), np.eye(4), 0.0, ids, feats, space)


def test_the_protocol_names_what_the_server_calls():
    assert set(MEMBERS) <= set(dir(Mapper))


@pytest.mark.parametrize("make", [lambda: OnlineMapper(MapConfig()), NoopMapper], ids=["OnlineMapper", "NoopMapper"])
def test_both_mappers_satisfy_the_protocol(make):
    m = make()
    assert isinstance(m, Mapper)
    for name in MEMBERS:   # every method takes the protocol's arguments, by the same names
        want = getattr(Mapper, name)
        if not callable(want):
            continue
        params = [p for p in inspect.signature(want).parameters.values() if p.name != "self"]
        inspect.signature(getattr(m, name)).bind(*[object()] * sum(p.default is p.empty for p in params),
                                                 **{p.name: p.default for p in params if p.default is not p.empty})
    assert isinstance(m.revision, int) and len(m) == 0
    before = m.revision
    report = m.add_frame(_frame(0))
    assert isinstance(report, FrameOutcome) and isinstance(report.keyframe, bool)
    assert isinstance(report.timings_ms, dict)
    assert (m.revision != before) == (len(m) > 0)     # the revision changes exactly when the map did
    assert isinstance(m.stats(), dict) and isinstance(m.state_dict(), dict)


def test_engine_mapper_reads_through_the_protocol():
    m: Mapper = OnlineMapper(MapConfig())
    m.add_frame(_frame(1))
    M = len(m)
    assert M > 0 and m.feature_dim == D and len(m.gaussians()) == M
    q = torch.nn.functional.normalize(torch.randn(2, D, dtype=torch.float32), dim=1)
    assert m.query(q).shape == (M, 2)
    assert m.classify(q, return_probs=True).shape == (M, 2)


def test_noop_mapper_keeps_nothing_and_refuses_map_reads():
    m = NoopMapper()
    for i in range(3):
        assert m.add_frame(_frame(i)).keyframe is False
    assert m.revision == 0 and len(m) == 0 and m.feature_dim is None
    q = torch.eye(D)[:1]
    for read in (m.gaussians, lambda: m.query(q), lambda: m.classify(q, return_probs=True)):
        with pytest.raises(ServiceError) as e:
            read()
        assert (e.value.code, e.value.http) == ("FAILED_PRECONDITION", 409) and "--mapper noop" in e.value.message
    restored = NoopMapperFactory().from_state(m.state_dict())
    assert restored.stats()["frames_received"] == 3


# --- the session domain: engine frames in, plain results out --------------------------------------


def _collect(session, items):
    """Accept (seq, frame-or-decoder) items; returns the results in order once all are done."""
    results, done = [], threading.Event()

    def on_done(r: FrameResult):
        results.append(r)
        if len(results) == len(items):
            done.set()

    for seq, frame in items:
        session.accept(seq, frame, on_done)
    assert done.wait(60)
    return results


def test_session_takes_frames_and_decoders_and_answers_plain_results(tmp_path):
    manager = SessionManager(settings(tmp_path), lambda: OnlineMapper(MapConfig()))
    try:
        s = manager.create("plain")

        def too_large():
            raise FrameTooLarge("color", "8000x8000 = 64000000 pixels exceeds the limit of 16777216")

        def bad_pose():
            raise FrameError("pose", "got 3 values, expected 16")

        items = [(1, _frame(1)), (2, lambda: _frame(2)), (5, too_large), (6, bad_pose), (7, lambda: 1 / 0)]
        r = _collect(s, items)
        assert [x.seq for x in r] == [1, 2, 5, 6, 7]
        assert r[0].status is FrameStatus.APPLIED and r[0].keyframe and r[0].num_gaussians > 0
        assert r[1].status in (FrameStatus.APPLIED, FrameStatus.SKIPPED) and r[1].code == ""
        assert (r[2].status, r[2].code, r[2].field) == (FrameStatus.REJECTED, "RESOURCE_EXHAUSTED", "color")
        assert (r[3].status, r[3].code, r[3].field) == (FrameStatus.REJECTED, "INVALID_ARGUMENT", "pose")
        assert (r[4].status, r[4].code) == (FrameStatus.REJECTED, "INTERNAL") and "ZeroDivisionError" in r[4].error
        assert [x.frames_processed for x in r] == [1, 2, 3, 4, 5] and r[-1].queue_depth == 0
        assert s.counters.frames_rejected == 3 and "ZeroDivisionError" in s.counters.last_error
        with pytest.raises(ServiceError) as e:       # sequence numbers only grow
            s.accept(7, _frame(8), lambda r: None)
        assert (e.value.code, e.value.field) == ("FAILED_PRECONDITION", "seq")
    finally:
        manager.shutdown()


def test_rest_reads_of_a_noop_session_are_409_not_500(tmp_path):
    with ServiceThread(settings(tmp_path, mapper="noop")) as svc, Client(svc.grpc_target, svc.http_url) as c:
        sid = c.create_session().id
        e0 = np.eye(D)[0].tolist()
        camera = {"pose": np.eye(4).reshape(-1).tolist(), "intrinsics": {"fx": 30, "fy": 30, "cx": 16, "cy": 12},
                  "width": 32, "height": 24}
        calls = [("post", "query", {"embedding": e0, "top_k": 3}), ("post", "segment", {"embeddings": [e0]}),
                 ("get", "export", None), ("post", "render", camera),
                 ("post", "render", camera | {"mode": "heatmap", "embedding": e0})]
        for method, path, body in calls:
            kw = {"json": body} if body is not None else {}
            r = getattr(c.http, method)(f"/v1/sessions/{sid}/{path}", **kw)
            assert r.status_code == 409, (path, r.status_code, r.text)
            assert "--mapper noop" in r.json()["detail"], path
        assert c.http.get(f"/v1/sessions/{sid}").status_code == 200
