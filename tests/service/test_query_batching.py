"""The per-session micro-batcher (unit, on a real session, and over REST); the search itself: tests/test_search*.py."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch
from embodiedsplat_client import Client, iter_dataset
from embodiedsplat_server.batching import QueryBatcher
from svc_helpers import D, with_perception

from embodiedsplat.errors import EmbeddingSpaceError


def ranked_reference(col: np.ndarray, k: int) -> np.ndarray:
    """Rows by score descending, then index ascending: a full sort."""
    return np.lexsort((np.arange(len(col)), -col.astype(np.float64)))[:k]


# -- the batcher on a real session ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def session(server, redkitchen_dir):
    with Client(server.grpc_target, server.http_url) as c:
        s = c.create_session(name="batching")
        s.stream(with_perception(iter_dataset(redkitchen_dir, limit=30)), total=30)
        yield s.id, server.manager.get(s.id)


def unit(rng, q):
    return torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((q, D)).astype(np.float32)), dim=-1)


def run_behind_lock(batcher, session, jobs_args):
    """Submit jobs while the batcher's leader is held before scoring, so all but the first queue into one batch."""
    results = [None] * len(jobs_args)

    def go(i, emb, k):
        results[i] = batcher.run(emb, k)

    with batcher.gate:
        threads = [threading.Thread(target=go, args=(0, *jobs_args[0]))]
        threads[0].start()
        while not (batcher._busy and not batcher._queue):   # the leader took its batch, waits for the lock
            time.sleep(0.001)
        for i, args in enumerate(jobs_args[1:], 1):
            threads.append(threading.Thread(target=go, args=(i, *args)))
            threads[-1].start()
        deadline = time.monotonic() + 30
        while len(batcher._queue) < len(jobs_args) - 1 and time.monotonic() < deadline:
            time.sleep(0.001)
    for t in threads:
        t.join(60)
    return results


def test_batched_equals_alone_and_engine(session):
    sid, s = session
    rng = np.random.default_rng(0)
    embs = [unit(rng, q) for q in (1, 1, 3, 1, 2)]
    ks = [10, 5000, 7, 1, 64]
    together = run_behind_lock(QueryBatcher(s), s, list(zip(embs, ks, strict=True)))
    assert together[1].timings_ms["batch_queries"] == 7        # jobs 1..4 shared one scoring pass
    for emb, k, job in zip(embs, ks, together, strict=True):
        assert job.error is None
        alone = QueryBatcher(s).run(emb, k)
        for name in ("rows", "vals", "xyz", "n_pos"):
            np.testing.assert_array_equal(getattr(job, name), getattr(alone, name))
        # the engine's own scores (its multi-column kernel: the one-column kernel rounds differently), full sort
        scores = s.mapper.query(torch.cat([emb, emb])).numpy()  # [M, 2q]
        for c in range(len(emb)):
            ref = ranked_reference(scores[:, c], k)
            np.testing.assert_array_equal(job.rows[c], ref)
            np.testing.assert_allclose(job.vals[c], scores[ref, c], atol=1e-6)
            np.testing.assert_array_equal(job.xyz[c], s.mapper.gaussians().means[torch.from_numpy(ref)].numpy())


def test_a_vector_shared_by_requests_is_scored_once(session):
    """Requests of one batch that send the same vector (a popular prompt's cached embedding) share one column,
    each with its own k, and get the answers they would get alone; the other columns are unaffected."""
    sid, s = session
    rng = np.random.default_rng(4)
    a, b = unit(rng, 1), unit(rng, 2)
    embs = [a, b, a.clone(), torch.cat([b[1:], a])]
    ks = [7, 20, 300, 12]
    together = run_behind_lock(QueryBatcher(s), s, list(zip(embs, ks, strict=True)))
    t = together[1].timings_ms
    assert t["batch_queries"] == 5 and t["batch_columns_scored"] == 3      # jobs 1-3: b[0], b[1], a of 5 vectors
    for emb, k, job in zip(embs, ks, together, strict=True):
        assert job.error is None and job.rows.shape == (len(emb), k)
        alone = QueryBatcher(s).run(emb, k)
        for name in ("rows", "vals", "xyz", "n_pos"):
            np.testing.assert_array_equal(getattr(job, name), getattr(alone, name))


def test_bad_request_fails_alone(session):
    _, s = session
    rng = np.random.default_rng(1)
    good, bad = unit(rng, 1), torch.ones(1, D + 3) / np.sqrt(D + 3)
    jobs = run_behind_lock(QueryBatcher(s), s, [(good, 5), (good, 5), (bad, 5), (good, 5)])
    assert isinstance(jobs[2].error, EmbeddingSpaceError)
    for j in (jobs[0], jobs[1], jobs[3]):
        assert j.error is None and j.rows.shape == (1, 5)
        np.testing.assert_array_equal(j.rows, jobs[0].rows)


def test_concurrent_rest_queries_match_sequential(session, server):
    sid, _ = session
    import httpx

    rng = np.random.default_rng(2)
    bodies = [{"embedding": (np.eye(D)[i % 4] + 0.3 * rng.standard_normal(D)).tolist(), "top_k": 8, "boxes": 3}
              for i in range(12)]
    bodies.append({"embedding": (np.eye(D)[:2] + 0.3 * rng.standard_normal((2, D))).tolist(), "top_k": 3, "boxes": 2})

    def strip(answer):
        return {k: v for k, v in answer.items() if k not in ("query_ms", "timings_ms")}

    with httpx.Client(base_url=server.http_url, timeout=60) as h:
        sequential = [strip(h.post(f"/v1/sessions/{sid}/query", json=b).json()) for b in bodies]
    live = server.manager.get(sid)
    with live.lock:   # a new map revision (the same map): the answers kept for the old one are not used
        live.mapper.revision += 1
    concurrent: list = [None] * len(bodies)
    start = threading.Barrier(len(bodies))

    def go(i):
        with httpx.Client(base_url=server.http_url, timeout=60) as h:
            start.wait()
            r = h.post(f"/v1/sessions/{sid}/query", json=bodies[i])
            assert r.status_code == 200, r.text
            concurrent[i] = r.json()

    threads = [threading.Thread(target=go, args=(i,)) for i in range(len(bodies))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert [strip(a) for a in concurrent] == sequential
    assert all(a["queries"][0]["boxes"] for a in sequential)
    assert set(concurrent[0]["timings_ms"]) >= {"batch_wait", "score_select", "gather", "answer", "batch_queries"}
    assert all(a["timings_ms"]["answer_cached"] == 0 for a in concurrent)


def test_a_deleted_session_is_freed_after_queries(server, redkitchen_dir):
    """Issue 12 row 11: the REST layer's batcher (a WeakKeyDictionary value) must not keep its session
    alive: query, then DELETE, and neither the session nor its map outlives it."""
    import gc
    import weakref

    import httpx

    refs = []
    with Client(server.grpc_target, server.http_url) as c, httpx.Client(base_url=server.http_url, timeout=60) as h:
        for i in range(3):
            s = c.create_session(name=f"freed-{i}")
            s.stream(with_perception(iter_dataset(redkitchen_dir, limit=4)), total=4)
            session = server.manager.get(s.id)
            refs += [weakref.ref(session), weakref.ref(session.mapper)]
            del session
            for _ in range(2):  # the second query on the same map builds the search cache's index too
                r = h.post(f"/v1/sessions/{s.id}/query", json={"embedding": np.eye(D)[i].tolist(), "top_k": 3})
                assert r.status_code == 200, r.text
            assert h.get(f"/v1/sessions/{s.id}").json()["query_cache_bytes"] > 0
            assert h.delete(f"/v1/sessions/{s.id}").status_code == 204
    gc.collect()
    assert [r() for r in refs] == [None] * len(refs)


@pytest.mark.parametrize("body,field", [
    (b"{not json", "body"), (b'{"top_k": -1, "embedding": [1.0]}', "top_k"), (b"{}", ""),
    (b'{"embedding": [1.0], "boxes": 99}', "boxes"), (b'{"embedding": [0.0, 0.0]}', "embedding"),
    (b'{"embedding": [[1.0, 2.0], [3.0]]}', "embedding"), (b'{"embedding": []}', "embedding"),
    (b'{"embedding": [1e39, 1.0]}', "embedding"), (b'{"texts": []}', "texts"),
])
def test_bad_query_is_a_problem_naming_the_field(server, body, field):
    import httpx

    with httpx.Client(base_url=server.http_url) as h:
        sid = h.post("/v1/sessions", json={}).json()["session_id"]
        r = h.post(f"/v1/sessions/{sid}/query", content=body, headers={"content-type": "application/json"})
    malformed = body.startswith(b"{not")   # malformed JSON is 400 on every route (issue 12, row 17)
    assert r.status_code == (400 if malformed else 422) and r.headers["content-type"] == "application/problem+json"
    problem = r.json()
    assert problem["code"] == "INVALID_ARGUMENT" and problem.get("field", "") == field, problem
