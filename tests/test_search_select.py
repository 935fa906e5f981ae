"""Ranked row selection, sampled thresholds, the threaded scoring pass and sparse region boxes."""

from __future__ import annotations

import types

import numpy as np
import pytest
import torch
from scipy import ndimage

from embodiedsplat import kernels, semantics
from embodiedsplat.errors import SearchError
from embodiedsplat.search import boxes_of_points, region_boxes, score_and_select, select_top, select_top_reference
from embodiedsplat.search import select as search_select
from embodiedsplat.search.select import RowSelector
from embodiedsplat.search.topk import CHUNK_ROWS


def ranked_reference(col: np.ndarray, k: int) -> np.ndarray:
    """Rows by score descending, then index ascending: a full sort."""
    return np.lexsort((np.arange(len(col)), -col.astype(np.float64)))[:k]


def positive_reference(col: np.ndarray) -> int:
    """The documented positive count: exact below 2 * SAMPLE_ROWS rows, else from rows 0, step, 2 step..."""
    m = len(col)
    step = m // search_select.SAMPLE_ROWS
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
    rows, vals, n_pos = select_top(torch.from_numpy(s), k)
    kk = min(k, m)
    assert rows.shape == vals.shape == (q, kk)
    for c in range(q):
        ref = ranked_reference(s[:, c], kk)
        np.testing.assert_array_equal(rows[c].numpy(), ref)
        np.testing.assert_array_equal(vals[c].numpy(), s[ref, c])
        assert int(n_pos[c]) == positive_reference(s[:, c])
        assert abs(int(n_pos[c]) - int((s[:, c] > 0).sum())) <= 0.03 * m  # the estimate is close
    ref_rows, ref_vals, ref_pos = select_top_reference(torch.from_numpy(s), k)
    assert torch.equal(rows, ref_rows) and torch.equal(vals, ref_vals) and torch.equal(n_pos, ref_pos)


def test_select_top_prefix_property():
    """The best k rows are the first k of the best K >= k: answers do not depend on K."""
    s = torch.from_numpy((np.random.default_rng(1).integers(0, 5, (100_000, 2)) / 5).astype(np.float32))
    big, _, _ = select_top(s, 5000)
    for k in (1, 10, 777):
        small, _, _ = select_top(s, k)
        assert torch.equal(small, big[:, :k])


@pytest.mark.parametrize("values", ["normal", "ties", "signed_zeros_and_infs", "subnormals"])
def test_ranked_candidates_are_a_full_sort(values):
    """``select.ranked`` (the numpy key sort the selection ranks its candidates with) against a full lexsort
    (score descending, then row ascending, -0.0 equal to 0.0) and against the compiled ``_ranked`` it replaced:
    the same rows and the same score bits, for every k, on ties, signed zeros, infinities and subnormals."""
    rng = np.random.default_rng(11)
    for n in (0, 1, 7, 1000, 8200):
        v = {"normal": lambda n=n: rng.standard_normal(n),
             "ties": lambda n=n: np.round(rng.standard_normal(n), 1),
             "signed_zeros_and_infs": lambda n=n: rng.choice([0.0, -0.0, 1.0, -1.0, np.inf, -np.inf], n),
             "subnormals": lambda n=n: rng.standard_normal(n) * 1e-40}[values]().astype(np.float32)
        cand = np.sort(rng.choice(10**7, n, replace=False)).astype(np.int64)
        for k in sorted({0, 1, n // 2, max(n - 1, 0), n, n + 3}):
            rows, vals = search_select.ranked(cand, v, k)
            ref = ranked_reference(v + np.float32(0.0), k)
            np.testing.assert_array_equal(rows, cand[ref])
            np.testing.assert_array_equal(vals.view(np.int32), v[ref].view(np.int32))
            old = search_select._ranked(cand, v, k)
            np.testing.assert_array_equal(rows, old[0])
            np.testing.assert_array_equal(vals.view(np.int32), old[1].view(np.int32))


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
    boxes = boxes_of_points(pts, val, n_boxes=50, voxel=0.05, min_count=1)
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
    got = boxes_of_points(chain, np.ones(len(chain)), n_boxes=10, voxel=1.0, min_count=1)
    assert sorted(b["count"] for b in got) == [1, 1, 4]
    # min_count and n_boxes
    assert all(b["count"] >= 100 for b in boxes_of_points(pts, val, 50, 0.05, 100))
    assert len(boxes_of_points(pts, val, 2, 0.05, 1)) == 2
    assert boxes_of_points(pts[:3], val[:3], 3) == []


def boxes_reference(pts, val, n_boxes=3, voxel=0.05, min_count=10) -> list[dict]:
    """Reference for :func:`boxes_of_points`, in float64 numpy + scipy: sorted unique voxel keys, the 26-neighbour
    graph by searchsorted, scipy's connected components numbered by their smallest key, sums by np.bincount (in
    point order), ranked by a stable sort of the negated sums."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pts, val = np.asarray(pts, np.float64), np.asarray(val, np.float64)
    if n_boxes == 0 or len(pts) < max(1, min_count):
        return []
    lo, hi = pts.min(0), pts.max(0)
    while np.prod(np.floor((hi - lo) / voxel) + 3) > 2.0**62:
        voxel *= 2
    cell = np.floor((pts - lo) / voxel).astype(np.int64) + 1
    d1, d2 = cell[:, 1].max() + 2, cell[:, 2].max() + 2
    ukey, vox = np.unique((cell[:, 0] * d1 + cell[:, 1]) * d2 + cell[:, 2], return_inverse=True)
    a, b = [], []
    for o in [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) > (0, 0, 0)]:
        t = ukey + (o[0] * d1 + o[1]) * d2 + o[2]
        at = np.minimum(np.searchsorted(ukey, t), len(ukey) - 1)
        hit = ukey[at] == t
        a.append(np.flatnonzero(hit))
        b.append(at[hit])
    a, b = np.concatenate(a), np.concatenate(b)
    v = len(ukey)
    _, comp = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(v, v)), directed=False)
    first = np.full(comp.max() + 1, v)
    np.minimum.at(first, comp, np.arange(v))               # ukey ascends: the smallest voxel index = smallest key
    label = np.argsort(np.argsort(first))[comp][vox.reshape(-1)]   # [P] components numbered by smallest key
    n = label.max() + 1
    count = np.bincount(label, minlength=n)
    total = np.bincount(label, weights=val, minlength=n)
    cmin, cmax = np.full((n, 3), np.inf), np.full((n, 3), -np.inf)
    np.minimum.at(cmin, label, pts)
    np.maximum.at(cmax, label, pts)
    keep = [c for c in np.argsort(-total, kind="stable") if count[c] >= min_count][:n_boxes]
    return [{"min": cmin[c].round(4).tolist(), "max": cmax[c].round(4).tolist(),
             "center": ((cmin[c] + cmax[c]) / 2).round(4).tolist(), "score": float(total[c] / count[c]),
             "count": int(count[c])} for c in keep]


@pytest.mark.parametrize("seed", range(6))
def test_boxes_equal_a_float64_reference(seed):
    """boxes_of_points (one compiled pass: hashed voxels, union-find) == the numpy / scipy reference, dict for
    dict and bit for bit, on query-like candidates (blobs of a few thousand points, kitchens 20 m apart, float32
    and float64), score ties (equal sums: the region with the smallest voxel key first), sums that overflow to
    +-inf and NaN, every n_boxes and min_count."""
    rng = np.random.default_rng(seed)
    for trial in range(25):
        blobs = int(rng.integers(1, 12))
        centres = rng.uniform(0, 4, (blobs, 3)) + 20.0 * rng.integers(0, 2, (blobs, 1)) * np.array([1, 0, 0])
        pts = np.concatenate([c + rng.normal(0, rng.uniform(0.005, 0.2), (int(rng.integers(1, 600)), 3))
                              for c in centres])
        pts = pts.astype(np.float32) if trial % 2 else pts
        n = len(pts)
        kind = trial % 4   # a query's scores; many equal values; equal sums among equal-size regions;
        val = (rng.random(n).astype(np.float32) if kind == 0 else np.round(rng.random(n), 1) if kind == 1
               else np.ones(n) if kind == 2 else rng.choice([1e308, -1e308, 0.5], n))   # inf, -inf and NaN sums
        voxel = float(rng.choice([0.02, 0.05, 0.3]))
        for n_boxes, min_count in ((3, 10), (1, 1), (50, 1), (7, int(rng.integers(2, 40)))):
            got = boxes_of_points(pts, val, n_boxes, voxel, min_count)
            ref = boxes_reference(pts, val, n_boxes, voxel, min_count)
            assert repr(got) == repr(ref), (trial, n_boxes, min_count)   # repr: NaN scores compare too
    tie = np.array([[0.5, 0.5, 0.5], [0.6, 0.5, 0.5], [3.5, 0.5, 0.5], [3.6, 0.5, 0.5]])  # two equal regions
    assert [b["min"][0] for b in boxes_of_points(tie[::-1], np.ones(4), 2, 1.0, 1)] == [0.5, 3.5]


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("k", [1, 10, 5000])
def test_threaded_row_blocks_match_full_sort(k, fused):
    """Row blocks scored by 1-3 threads (blocks taken in any order, selectors merged) == the engine
    kernel's full [M, Q] scores ranked by select_top (ties in index order), with the fused
    score-and-threshold kernel and with score blocks scanned afterwards."""
    rng = np.random.default_rng(k)
    m, s, n_codes, d = 5 * CHUNK_ROWS + 123, 3, 24, 16
    idx = torch.from_numpy(rng.integers(0, n_codes, (m, s)).astype(np.int32))
    w = torch.from_numpy((rng.integers(0, 4, (m, s)) / 4).astype(np.float32))  # dead slots, many ties
    codebook = torch.nn.functional.normalize(torch.randn(n_codes, d, generator=torch.Generator().manual_seed(k)), dim=-1)
    g = types.SimpleNamespace(features=None, sem_idx=idx, sem_w=w, codebook=codebook)
    emb = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((5, d)).astype(np.float32)), dim=-1)
    entry = semantics.codebook_similarity(torch.arange(n_codes, dtype=torch.int32)[:, None], torch.ones(n_codes, 1),
                                          codebook, emb)
    ref = select_top(kernels.sparse_weighted_sum(idx, w, entry), k)
    for workers in (1, 2, 3):
        rows, vals, n_pos, mm = score_and_select(g, emb, k, workers=workers, fused=fused)
        assert mm == m
        assert torch.equal(rows, ref[0]) and torch.equal(vals, ref[1]) and torch.equal(n_pos, ref[2]), workers


def test_feed_selected_equals_feed():
    """A RowSelector fed the fused kernel's entries holds what a dense scan of the same rows keeps
    (kept rows, their scores, counts past the buffer, positives)."""
    rng = np.random.default_rng(3)
    m, q = 60_000, 4
    idx = torch.from_numpy(rng.integers(0, 50, (m, 3)).astype(np.int32))
    w = torch.from_numpy(rng.random((m, 3)).astype(np.float32) - 0.2)
    table = torch.from_numpy(rng.standard_normal((50, q)).astype(np.float32))
    full = kernels.sparse_weighted_sum(idx, w, table).numpy()
    thr = np.quantile(full, [0.9, 0.5, 0.99, 0.0], axis=0).diagonal().astype(np.float32)  # col 1 overflows
    dense, fused = RowSelector(m, 300, thr), RowSelector(m, 300, thr)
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




def test_region_boxes_and_bad_inputs():
    """region_boxes of a [M] score column = boxes_of_points of its best candidates; malformed inputs
    are SearchErrors naming the argument."""
    rng = np.random.default_rng(4)
    means = torch.from_numpy(np.concatenate([c + rng.normal(0, 0.03, (400, 3)) for c in ((0, 0, 0), (1, 1, 1))])
                             .astype(np.float32))
    scores = torch.from_numpy(np.concatenate([rng.uniform(0.5, 1, 400), rng.uniform(-1, 0.4, 400)]).astype(np.float32))
    boxes = region_boxes(means, scores, 2)
    assert boxes and all(np.all(np.abs(b["center"]) < 0.2) for b in boxes)   # the well-scoring cluster only
    assert region_boxes(means, scores, 0) == []
    with pytest.raises(SearchError, match="means"):
        region_boxes(means[:, :2], scores)
    with pytest.raises(SearchError, match="scores"):
        region_boxes(means, scores[:5])
    with pytest.raises(SearchError, match="n_boxes"):
        region_boxes(means, scores, -1)
    with pytest.raises(SearchError, match="pts"):
        boxes_of_points(np.full((20, 3), np.nan), np.ones(20))
    with pytest.raises(SearchError, match="voxel"):
        boxes_of_points(np.zeros((20, 3)), np.ones(20), voxel=0.0)
    with pytest.raises(SearchError, match="scores"):
        select_top(torch.zeros(5), 1)
    with pytest.raises(SearchError, match="k"):
        select_top(torch.zeros(5, 1), -1)
