"""How queries share the machine with a live stream: the answers of the current map revision are kept
(server/embodiedsplat_server/answer_cache.py), and a batch scores on fewer threads while the session's worker
has more than ``--query-yield-depth`` frames queued (``--query-workers-ingesting``). Neither changes an answer."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from embodiedsplat_client import Client, iter_dataset
from embodiedsplat_server.answer_cache import MAX_ROWS, AnswerCache, request_key
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.batching import QueryBatcher
from embodiedsplat_server.embeddings import query_embeddings
from embodiedsplat_server.settings import Settings
from pydantic import ValidationError
from svc_helpers import D, settings, with_perception


def unit(rng, q):
    return torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((q, D)).astype(np.float32)), dim=-1)


# -- the answer cache on its own ------------------------------------------------------------------------------
def test_answers_are_kept_for_one_revision_only():
    c = AnswerCache(capacity=4)
    assert c.get(1, "a") is None
    assert c.put(1, "a", "A1", rows=11) and c.get(1, "a") == "A1"
    assert c.get(2, "a") is None                      # the map moved on: not the answer of revision 2
    assert c.put(2, "b", "B2", rows=11)               # the first answer of a newer revision drops the older ones
    assert c.get(1, "a") is None and c.get(2, "a") is None and c.get(2, "b") == "B2"
    assert not c.put(1, "a", "A1", rows=11)           # a batch that searched an older view comes back late
    assert c.get(2, "a") is None and len(c) == 1
    assert (c.hits, c.misses) == (2, 5)


def test_answer_cache_bounds():
    c = AnswerCache(capacity=3, total_rows=100)
    for i in range(5):
        c.put(7, i, f"x{i}", rows=10)
    assert len(c) == 3 and c.get(7, 0) is None and c.get(7, 1) is None and c.get(7, 4) == "x4"   # LRU
    c.get(7, 2)                                       # used: kept, 3 is now the oldest
    c.put(7, 5, "x5", rows=10)
    assert c.get(7, 3) is None and c.get(7, 2) == "x2"
    c.put(7, "big", "B", rows=85)                     # the row budget drops the least recently used
    assert c.stats()["rows"] <= 100 and c.get(7, "big") == "B" and c.get(7, 4) is None
    assert not c.put(7, "huge", "H", rows=101)        # larger than the whole budget
    assert not AnswerCache().put(7, "k", "K", rows=MAX_ROWS + 1)
    off = AnswerCache(capacity=0)
    assert not off.put(7, "k", "K", rows=1) and off.get(7, "k") is None
    with pytest.raises(ValueError, match="capacity"):
        AnswerCache(capacity=-1)


def test_request_key_tells_requests_apart():
    e = np.eye(3, dtype=np.float32)
    base = request_key(e, ["a", "b", "c"], 10, 3)
    assert request_key(e.copy(), ["a", "b", "c"], 10, 3) == base
    e2 = e.copy()
    e2[1, 2] = np.nextafter(np.float32(0), np.float32(1))   # one bit of one vector
    others = [request_key(e2, ["a", "b", "c"], 10, 3), request_key(e, ["a", "b", "d"], 10, 3),
              request_key(e, ["a", "bc", ""], 10, 3), request_key(e, None, 10, 3),
              request_key(e, ["a", "b", "c"], 11, 3), request_key(e, ["a", "b", "c"], 10, 2)]
    assert len({base, *others}) == 7


def test_settings_are_validated():
    for field, bad in (("query_answer_cache", -1), ("query_workers_ingesting", -1), ("query_workers_ingesting", 65)):
        with pytest.raises(ValidationError, match=field):
            Settings(**{field: bad})
    class Session:
        pass

    for bad in (0, -2, True):
        with pytest.raises(ValueError, match="workers_ingesting"):
            QueryBatcher(Session(), workers_ingesting=bad)


# -- through a server --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def streamed(server, redkitchen_dir):
    with Client(server.grpc_target, server.http_url) as c:
        s = c.create_session(name="scheduling")
        frames = list(with_perception(iter_dataset(redkitchen_dir, limit=60)))
        s.stream(frames[:30], total=30)
        yield c, s, server.manager.get(s.id), frames[30:]


def _answer(s, emb, **kw):
    a = s.query(embedding=emb.tolist(), **kw)
    return a, {k: a[k] for k in ("num_gaussians", "queries")}


def test_a_repeated_query_is_answered_from_the_cache_until_the_map_changes(streamed):
    _, s, session, rest = streamed
    emb = unit(np.random.default_rng(0), 2).numpy()
    first, body = _answer(s, emb, top_k=20, boxes=2)
    again, body_again = _answer(s, emb, top_k=20, boxes=2)
    assert first["timings_ms"]["answer_cached"] == 0 and again["timings_ms"]["answer_cached"] == 1
    assert "score_select" not in again["timings_ms"] and body_again == body
    other, _ = _answer(s, emb, top_k=21, boxes=2)            # another top_k: another answer
    assert other["timings_ms"]["answer_cached"] == 0
    revision = session.mapper.revision
    result = s.stream(rest, total=len(rest))                 # keyframes: a new map revision
    assert sum(a.keyframe for a in result.acks) >= 1 and session.mapper.revision > revision
    fresh, body_fresh = _answer(s, emb, top_k=20, boxes=2)
    assert fresh["timings_ms"]["answer_cached"] == 0 and body_fresh["num_gaussians"] == len(session.mapper)
    # what a search of the new map answers (scored afresh by the batcher, no REST cache involved), for the
    # vectors as the server normalises them
    job = QueryBatcher(session).run(query_embeddings(None, emb.tolist(), session, None), 20)
    for q, answer in enumerate(body_fresh["queries"]):
        assert [t["index"] for t in answer["top"]] == job.rows[q, :20].tolist()
    assert _answer(s, emb, top_k=20, boxes=2)[0]["timings_ms"]["answer_cached"] == 1


def test_no_answer_cache_setting(tmp_path, redkitchen_dir):
    frames = list(with_perception(iter_dataset(redkitchen_dir, limit=20)))
    emb = np.eye(D, dtype=np.float32)[:2] + 0.1
    with ServiceThread(settings(tmp_path, query_answer_cache=0)) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session()
        s.stream(frames, total=len(frames))
        answers = [s.query(embedding=emb.tolist(), top_k=5) for _ in range(2)]
    assert [a["timings_ms"]["answer_cached"] for a in answers] == [0, 0]
    assert answers[0]["queries"] == answers[1]["queries"]


def test_a_batch_scores_on_fewer_threads_while_the_stream_has_frames(streamed):
    """``workers_ingesting``: one scoring thread while more than ``yield_depth`` frames are queued for the
    worker, the engine's default otherwise; the answers are the same bits either way (the engine's ranking
    does not depend on its workers: tests/test_search_select.py)."""
    _, _, session, _ = streamed
    emb = unit(np.random.default_rng(1), 5)
    batcher = QueryBatcher(session, workers_ingesting=1, yield_depth=4)
    idle = batcher.run(emb, 300)
    assert idle.error is None and idle.timings_ms["score_workers"] == 2
    seen = {}
    for queued in (4, 5):                   # as if frames were queued behind the worker
        with session.seq_lock:
            session._depth += queued
        try:
            seen[queued] = batcher.run(emb, 300)
        finally:
            with session.seq_lock:
                session._depth -= queued
    assert seen[4].timings_ms["score_workers"] == 2 and seen[4].timings_ms["ingest_yield"] == 0
    busy = seen[5]
    assert busy.error is None and busy.timings_ms["score_workers"] == 1
    for name in ("rows", "vals", "xyz", "n_pos"):
        np.testing.assert_array_equal(getattr(busy, name), getattr(idle, name))
    assert QueryBatcher(session).score_workers(session) == 2     # None: the engine's default always
