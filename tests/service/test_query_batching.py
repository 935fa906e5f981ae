"""Query path: ranked row selection, sparse region boxes, the per-session micro-batcher (unit and over REST)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch
from embodiedsplat_client import Client, iter_dataset
from embodiedsplat_server import regions
from embodiedsplat_server.batching import QueryBatcher
from scipy import ndimage
from svc_helpers import D, with_perception

from embodiedsplat.errors import EmbeddingSpaceError


def ranked_reference(col: np.ndarray, k: int) -> np.ndarray:
    """Rows by score descending, then index ascending: a full sort."""
    return np.lexsort((np.arange(len(col)), -col.astype(np.float64)))[:k]


def positive_reference(col: np.ndarray) -> int:
    """The documented positive count: exact below 2 * SAMPLE_ROWS rows, else from rows 0, step, 2 step..."""
    m = len(col)
    step = m // regions.SAMPLE_ROWS
    if step < 2:
        return int((col > 0).sum())
    sample = col[::step]
    return (int((sample > 0).sum()) * m + len(sample) // 2) // len(sample)  # round half up


@pytest.mark.parametrize("m,q,k,levels", [
    (1, 1, 5, 3), (100, 3, 0, 3), (1000, 2, 1000, 2),          # tiny, k = 0, k = M
    (200_000, 3, 5000, 7),                                      # sampled thresholds, massive ties
    (200_000, 2, 300, 1_000_000),                               # sampled thresholds, few ties
    (150_000, 2, 20_000, 4),                                    # more candidates than the buffer: full rescan
])
def test_select_top_matches_full_sort(m, q, k, levels):
    rng = np.random.default_rng(m + q + k)
    s = (rng.integers(-levels, levels, (m, q)) / levels).astype(np.float32)
    s[rng.random((m, q)) < 0.1] = 0.0
    rows, vals, n_pos = regions.select_top(torch.from_numpy(s), k)
    kk = min(k, m)
    assert rows.shape == vals.shape == (q, kk)
    for c in range(q):
        ref = ranked_reference(s[:, c], kk)
        np.testing.assert_array_equal(rows[c].numpy(), ref)
        np.testing.assert_array_equal(vals[c].numpy(), s[ref, c])
        assert int(n_pos[c]) == positive_reference(s[:, c])
        assert abs(int(n_pos[c]) - int((s[:, c] > 0).sum())) <= 0.03 * m  # the estimate is close
    ref_rows, ref_vals, ref_pos = regions.select_top_reference(torch.from_numpy(s), k)
    assert torch.equal(rows, ref_rows) and torch.equal(vals, ref_vals) and torch.equal(n_pos, ref_pos)


def test_select_top_prefix_property():
    """The best k rows are the first k of the best K >= k: answers do not depend on K."""
    s = torch.from_numpy((np.random.default_rng(1).integers(0, 5, (100_000, 2)) / 5).astype(np.float32))
    big, _, _ = regions.select_top(s, 5000)
    for k in (1, 10, 777):
        small, _, _ = regions.select_top(s, k)
        assert torch.equal(small, big[:, :k])


def dense_components(pts: np.ndarray, voxel: float) -> list[frozenset[int]]:
    """Reference: a dense voxel grid and scipy's 26-connected labelling."""
    cell = np.floor((pts - pts.min(0)) / voxel).astype(np.int64)
    grid = np.zeros(tuple(cell.max(0) + 1), bool)
    grid[tuple(cell.T)] = True
    labels, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    lab = labels[tuple(cell.T)]
    return sorted((frozenset(np.flatnonzero(lab == c).tolist()) for c in np.unique(lab)), key=min)


def test_boxes_match_dense_labelling():
    rng = np.random.default_rng(3)
    centres = rng.uniform(0, 2, (12, 3))
    pts = np.concatenate([c + rng.normal(0, 0.04, (int(rng.integers(5, 300)), 3)) for c in centres])
    val = rng.uniform(0.1, 1, len(pts))
    boxes = regions.boxes_of_points(pts, val, n_boxes=50, voxel=0.05, min_count=1)
    comps = dense_components(pts, 0.05)
    assert sorted(b["count"] for b in boxes) == sorted(len(c) for c in comps)
    totals = sorted((val[list(c)].sum() for c in comps), reverse=True)
    np.testing.assert_allclose([b["score"] * b["count"] for b in boxes], totals, rtol=1e-9)
    for b in boxes:  # each box is the bounding box of one reference component
        c = next(c for c in comps if len(c) == b["count"] and np.isclose(val[list(c)].mean(), b["score"]))
        np.testing.assert_allclose(b["min"], pts[list(c)].min(0).round(4), atol=1e-4)
        np.testing.assert_allclose(b["max"], pts[list(c)].max(0).round(4), atol=1e-4)
    # 26-connectivity: voxels touching at a corner join, a one-voxel gap separates
    chain = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [2, 3, 1], [5, 5, 5], [7, 5, 5]]) + 0.5
    got = regions.boxes_of_points(chain, np.ones(len(chain)), n_boxes=10, voxel=1.0, min_count=1)
    assert sorted(b["count"] for b in got) == [1, 1, 4]
    # min_count and n_boxes
    assert all(b["count"] >= 100 for b in regions.boxes_of_points(pts, val, 50, 0.05, 100))
    assert len(regions.boxes_of_points(pts, val, 2, 0.05, 1)) == 2
    assert regions.boxes_of_points(pts[:3], val[:3], 3) == []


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
    """Submit jobs while the session lock is held, so all but the first queue into one batch."""
    results = [None] * len(jobs_args)

    def go(i, emb, k):
        results[i] = batcher.run(emb, k)

    with session.lock:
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


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("k", [1, 10, 5000])
def test_threaded_row_blocks_match_full_sort(k, fused):
    """Row blocks scored by 1-3 threads (blocks taken in any order, selectors merged) == the engine
    kernel's full [M, Q] scores ranked by select_top (ties in index order), with the fused
    score-and-threshold kernel and with score blocks scanned afterwards."""
    import types

    from embodiedsplat_server.batching import CHUNK_ROWS, score_and_select

    from embodiedsplat import kernels, semantics

    rng = np.random.default_rng(k)
    m, s, n_codes, d = 5 * CHUNK_ROWS + 123, 3, 24, 16
    idx = torch.from_numpy(rng.integers(0, n_codes, (m, s)).astype(np.int32))
    w = torch.from_numpy((rng.integers(0, 4, (m, s)) / 4).astype(np.float32))  # dead slots, many ties
    codebook = torch.nn.functional.normalize(torch.randn(n_codes, d, generator=torch.Generator().manual_seed(k)), dim=-1)
    g = types.SimpleNamespace(features=None, sem_idx=idx, sem_w=w, codebook=codebook)
    emb = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((5, d)).astype(np.float32)), dim=-1)
    entry = semantics.codebook_similarity(torch.arange(n_codes, dtype=torch.int32)[:, None], torch.ones(n_codes, 1),
                                          codebook, emb)
    ref = regions.select_top(kernels.sparse_weighted_sum(idx, w, entry), k)
    for workers in (1, 2, 3):
        rows, vals, n_pos, mm = score_and_select(None, g, emb, k, workers=workers, fused=fused)
        assert mm == m
        assert torch.equal(rows, ref[0]) and torch.equal(vals, ref[1]) and torch.equal(n_pos, ref[2]), workers


def test_feed_selected_equals_feed():
    """A RowSelector fed the fused kernel's entries holds what a dense scan of the same rows keeps
    (kept rows, their scores, counts past the buffer, positives)."""
    from embodiedsplat import kernels

    rng = np.random.default_rng(3)
    m, q = 60_000, 4
    idx = torch.from_numpy(rng.integers(0, 50, (m, 3)).astype(np.int32))
    w = torch.from_numpy(rng.random((m, 3)).astype(np.float32) - 0.2)
    table = torch.from_numpy(rng.standard_normal((50, q)).astype(np.float32))
    full = kernels.sparse_weighted_sum(idx, w, table).numpy()
    thr = np.quantile(full, [0.9, 0.5, 0.99, 0.0], axis=0).diagonal().astype(np.float32)  # col 1 overflows
    dense, fused = regions.RowSelector(m, 300, thr), regions.RowSelector(m, 300, thr)
    for r0 in range(0, m, 25_000):
        r1 = min(m, r0 + 25_000)
        dense.feed(np.ascontiguousarray(full[r0:r1]), r0)
        fused.feed_selected(*(t.numpy() for t in kernels.sparse_weighted_sum_select(
            idx, w, table, torch.from_numpy(thr), rows=(r0, r1))))
    assert (dense.n_cand == fused.n_cand).all() and (dense.n_pos == fused.n_pos).all()
    assert dense.n_cand[1] > dense.cap
    for c in range(q):
        n = min(dense.n_cand[c], dense.cap)
        assert (dense.cand[c, :n] == fused.cand[c, :n]).all() and (dense.cand_val[c, :n] == fused.cand_val[c, :n]).all()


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
