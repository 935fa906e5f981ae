"""Queries search the session's query view (server/embodiedsplat_server/query_view.py): the same answers as the
live map, no wait for a writer that holds the session lock, every acknowledged keyframe visible."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from embodiedsplat_client import Client, iter_dataset
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.batching import QueryBatcher
from svc_helpers import D, settings, with_perception


def unit(rng, q):
    return torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((q, D)).astype(np.float32)), dim=-1)


@pytest.fixture(scope="module")
def streamed(server, redkitchen_dir):
    with Client(server.grpc_target, server.http_url) as c:
        s = c.create_session(name="view")
        frames = list(with_perception(iter_dataset(redkitchen_dir, limit=60)))
        s.stream(frames[:30], total=30)
        yield c, s, server.manager.get(s.id), frames[30:]


def test_view_answers_are_the_live_maps(streamed):
    _, _, session, _ = streamed
    rng = np.random.default_rng(0)
    emb = unit(rng, 3)
    job = QueryBatcher(session).run(emb, 500)
    assert job.error is None
    view = session.query_view()
    assert view is not None and view.revision == session.mapper.revision and len(view) == len(session.mapper)
    with session.lock:
        live = session.mapper.top_k(emb, 500, use_index=False)
    np.testing.assert_array_equal(job.rows, live.rows.numpy())
    np.testing.assert_array_equal(job.vals, live.scores.numpy())
    np.testing.assert_array_equal(job.xyz, live.xyz.numpy())
    np.testing.assert_array_equal(job.n_pos, live.n_pos.numpy())
    # the view is a copy: writing the live map's arrays does not change it
    g = session.mapper.gaussians()
    assert view.sem_w.data_ptr() != g.sem_w.data_ptr() and view.means.data_ptr() != g.means.data_ptr()


def test_a_query_does_not_wait_for_a_frame_being_applied(streamed):
    """While the writer holds the session lock for a frame, a query answers from the view of the map before it."""
    _, _, session, _ = streamed
    rng = np.random.default_rng(1)
    emb = unit(rng, 1)
    before = QueryBatcher(session).run(emb, 10)
    answered = threading.Event()
    out = {}

    def query():
        out["job"] = QueryBatcher(session).run(emb, 10)
        answered.set()

    with session.lock:                     # what the worker holds while it fuses a keyframe
        session._applying = True
        session.mapper.revision += 1       # the map changes under the lock
        try:
            t = threading.Thread(target=query)
            t.start()
            assert answered.wait(60), "the query waited for the writer"
        finally:
            session._applying = False
    t.join(60)
    job = out["job"]
    assert job.error is None
    np.testing.assert_array_equal(job.rows, before.rows)
    assert session.query_view().revision == session.mapper.revision   # refreshed once the writer is done


def test_acknowledged_keyframes_are_in_the_next_answer(streamed):
    c, s, session, rest = streamed
    rng = np.random.default_rng(2)
    emb = unit(rng, 2)
    QueryBatcher(session).run(emb, 5)      # the session is being queried: the worker keeps its view fresh
    old = session.query_view()
    old_book = old.codebook.clone()
    result = s.stream(rest, total=len(rest))
    assert sum(a.keyframe for a in result.acks) >= 1
    view = session._view
    assert view is not None and view.revision == session.mapper.revision     # published by the worker
    answer = s.query(embedding=emb.numpy().tolist(), top_k=5)
    assert answer["num_gaussians"] == len(session.mapper)
    # the codebook rows an older view shares with the map were not written by the keyframes since
    assert len(view.codebook) > len(old.codebook)
    assert torch.equal(old.codebook, old_book) and torch.equal(view.codebook[:len(old_book)], old_book)


def test_a_rest_query_waiting_for_its_batch_does_not_hold_the_view(streamed, monkeypatch):
    """A REST query keeps only the revision of the view it looked at (for its answer cache), not the view: while
    it waits for its batch, a newer view may be published, and the older view's buffer must then be free to be
    refreshed in place at the next keyframe (a request holding it forced a full copy of the map instead)."""
    _, s, session, _ = streamed
    seen = []
    run = QueryBatcher.run

    def waiting(self, emb, k, features="2d"):   # the request is waiting for its batch: the map moves on
        with session.lock:
            session._views.full(session.mapper)  # a new view; the one the request looked at is now the spare
        spare = session._views._spare
        seen.append(spare is not None and spare.free)
        return run(self, emb, k, features)

    session.query_view()
    monkeypatch.setattr(QueryBatcher, "run", waiting)
    out = s.query(embedding=unit(np.random.default_rng(4), 1)[0].tolist(), top_k=5)
    assert seen == [True] and len(out["queries"][0]["top"]) == 5


def test_no_snapshot_flag_reads_the_live_map(tmp_path, redkitchen_dir):
    """``--no-query-snapshot``: no view, the same answers as a server with one."""
    frames = list(with_perception(iter_dataset(redkitchen_dir, limit=20)))
    emb = np.eye(D)[:2] + 0.1
    answers = []
    for snap in (True, False):
        with ServiceThread(settings(tmp_path / str(snap), query_snapshot=snap)) as svc, \
                Client(svc.grpc_target, svc.http_url) as c:
            s = c.create_session()
            s.stream(frames, total=len(frames))
            a = s.query(embedding=emb.tolist(), top_k=20)
            assert (svc.manager.get(s.id)._view is None) == (not snap)
            answers.append([q["top"] for q in a["queries"]])
    assert answers[0] == answers[1]


def test_a_batch_yields_to_a_stream_that_fell_behind(streamed):
    """``--query-yield-ms``: while more than ``yield_depth`` frames are queued a batch waits for the worker,
    and goes on as soon as the queue is short again (well before its timeout)."""
    import time

    _, _, session, _ = streamed
    emb = unit(np.random.default_rng(3), 1)
    batcher = QueryBatcher(session, yield_ms=60_000, yield_depth=8)
    out = {}
    with session.seq_lock:
        session._depth += 20                    # as if 20 frames were queued behind the worker
    try:
        t = threading.Thread(target=lambda: out.update(job=batcher.run(emb, 5)))
        t.start()
        time.sleep(0.5)
        assert "job" not in out                 # waiting for the stream to catch up
    finally:
        with session.seq_lock:
            session._depth -= 20
        with session._progress:
            session._progress.notify_all()      # what the worker does after each frame
    t.join(60)
    job = out["job"]
    assert job.error is None and job.rows.shape == (1, 5)
    assert 400 <= job.timings_ms["ingest_yield"] < 60_000
    assert QueryBatcher(session, yield_ms=60_000).run(emb, 5).timings_ms["ingest_yield"] == 0   # nothing queued


def _same(view, g) -> bool:
    return (len(view) == len(g) and torch.equal(view.means, g.means) and torch.equal(view.sem_idx, g.sem_idx)
            and torch.equal(view.sem_w, g.sem_w))


def test_views_refreshed_in_place_equal_a_full_copy(redkitchen_dir):
    """The keeper copies only the rows a keyframe fused or appended into the older buffer: every view it
    publishes equals the live map, a view still read is never written, and a change the worker did not
    follow (here a floater removal outside a frame) makes a full copy."""
    from embodiedsplat import MapConfig, OnlineMapper
    from embodiedsplat_server.codec import decode_frame
    from embodiedsplat_server.query_view import ViewKeeper

    mapper = OnlineMapper(MapConfig(keep_keyframe_depth=True))
    frames = [decode_frame(f) for f in with_perception(list(iter_dataset(redkitchen_dir, limit=300))[::5])]
    keeper = ViewKeeper()
    held = []                               # views a "query" still reads, with what they showed when published
    for i, frame in enumerate(frames):
        if keeper.view is None and len(mapper):
            keeper.full(mapper)
        before = mapper.revision
        report = mapper.add_frame(frame)
        if keeper.view is None or not report.keyframe:
            continue
        if i == 40:                         # the map changes outside a frame: the keeper cannot follow it
            assert mapper.remove_floaters() >= 0
        view = keeper.refresh(mapper, before)
        assert view.revision == mapper.revision and _same(view, mapper.gaussians())
        if i % 3 == 0:                      # keep this one alive a while: its buffer must not be reused
            held.append((view, view.means.clone(), view.sem_idx.clone(), view.sem_w.clone()))
        if len(held) > 2:
            held.pop(0)
        for v, means, idx, w in held:
            assert torch.equal(v.means, means) and torch.equal(v.sem_idx, idx) and torch.equal(v.sem_w, w)
    st = keeper.stats
    assert st["incremental"] >= 3 and st["full"] >= 3, st     # both paths ran (held views force full copies)
    assert 0 < st["rows_copied"] < st["incremental"] * len(mapper)
    assert keeper.nbytes >= 2 * keeper.view.buffer.size * (12 + 2 * keeper.view.sem_idx.shape[1] * 4) // 2
    keeper.drop()
    assert keeper.view is None and keeper.nbytes == 0
