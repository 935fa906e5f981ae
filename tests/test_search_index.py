"""The inverted entry index, the pruned search pass and the search cache: same answers as scoring every row."""

from __future__ import annotations

import types

import numpy as np
import pytest
import torch

from embodiedsplat import kernels, semantics
from embodiedsplat.errors import SearchError
from embodiedsplat.search import EntryIndex, SearchCache, score_and_select, search, select_top
from embodiedsplat.search import topk as search_topk


def _field(rng, m, s, n_codes, dtype=torch.float32, group=1):
    """A sparse field like the engine's: 1..s live slots per row, dead slots (weight 0) with stale ids,
    some rows with no live slot at all. ``group`` > 1: a row's entries come from one group of
    ``group`` consecutive codes (as a Gaussian's entries come from views of one object)."""
    if group > 1:
        base = rng.integers(0, n_codes // group, (m, 1)) * group
        idx = (base + rng.integers(0, group, (m, s))).astype(np.int32)
    else:
        idx = rng.integers(0, n_codes, (m, s)).astype(np.int32)
    w = rng.random((m, s)).astype(np.float32) + 0.05
    live_slots = rng.integers(1, s + 1, m)
    w[np.arange(s)[None, :] >= live_slots[:, None]] = 0.0
    w[rng.random(m) < 0.02] = 0.0                                   # Gaussians without semantics
    return torch.from_numpy(idx), torch.from_numpy(w).to(dtype)


def test_build_matches_reference_postings():
    rng = np.random.default_rng(0)
    idx, w = _field(rng, 5000, 4, 37)
    index = EntryIndex.build(idx, w, 37)
    for e in range(37):
        ref = np.flatnonzero(((idx.numpy() == e) & (w.numpy() > 0)).any(1))
        got = index.rows[index.offsets[e]:index.offsets[e + 1]]
        # a row holding e in two live slots is listed twice; the set and the order are what matter
        assert (np.diff(got) >= 0).all()
        np.testing.assert_array_equal(np.unique(got), ref)
    assert index.offsets[-1] == int((w > 0).sum())


def test_build_refuses_out_of_range_ids():
    idx = torch.tensor([[0, 5]], dtype=torch.int32)
    assert EntryIndex.build(idx, torch.tensor([[1.0, 1.0]]), 3) is None
    assert EntryIndex.build(idx, torch.tensor([[1.0, 0.0]]), 3) is not None  # dead slots are ignored


def test_bad_inputs_are_typed_errors():
    idx = torch.zeros((4, 2), dtype=torch.int32)
    with pytest.raises(SearchError, match="sem_w"):
        EntryIndex.build(idx, torch.ones(4, 3), 3)
    with pytest.raises(SearchError, match="sem_idx"):
        EntryIndex.build(idx[0], torch.ones(2), 3)
    index = EntryIndex.build(idx, torch.ones(4, 2), 3)
    with pytest.raises(SearchError, match="entry"):
        index.candidates(np.zeros((5, 2), np.float32), np.zeros(2, np.float32), 10)
    with pytest.raises(SearchError, match="thr"):
        index.candidates(np.zeros((3, 2), np.float32), np.zeros(3, np.float32), 10)


def test_candidates_are_the_rows_with_a_hot_entry():
    rng = np.random.default_rng(1)
    idx, w = _field(rng, 4000, 3, 50)
    index = EntryIndex.build(idx, w, 50)
    entry = rng.standard_normal((50, 2)).astype(np.float32)
    thr = np.array([1.5, 2.0], np.float32)
    got = index.candidates(entry, thr, limit=4000)
    hot = (entry >= thr - 1e-5).any(1)
    ref = np.flatnonzero((hot[idx.numpy()] & (w.numpy() > 0)).any(1))
    np.testing.assert_array_equal(got, ref)
    assert index.candidates(entry, thr, limit=len(ref) - 1) is None


@pytest.mark.parametrize("wdtype", [torch.float32, torch.float16])
@pytest.mark.parametrize("k", [10, 5000])
def test_pruned_pass_equals_full_pass(wdtype, k):
    """Many objects, a Gaussian's entries from views of one of them: the pruned pass scores a small
    part of the map and returns exactly what the reference (all scores, then select_top) returns."""
    rng = np.random.default_rng(k)
    m, s, n_codes, d, group = 300_000, 5, 3000, 32, 10
    idx, w = _field(rng, m, s, n_codes, wdtype, group=group)
    centres = rng.standard_normal((n_codes // group, d)).astype(np.float32)
    views = np.repeat(centres, group, axis=0) + 0.3 * rng.standard_normal((n_codes, d)).astype(np.float32)
    codebook = torch.nn.functional.normalize(torch.from_numpy(views), dim=-1)
    g = types.SimpleNamespace(features=None, sem_idx=idx, sem_w=w, codebook=codebook)
    emb = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((6, d)).astype(np.float32)), dim=-1)
    entry = semantics.codebook_similarity(torch.arange(n_codes, dtype=torch.int32)[:, None], torch.ones(n_codes, 1),
                                          codebook, emb)
    ref = select_top(kernels.sparse_weighted_sum(idx, w, entry), k)
    index = EntryIndex.build(idx, w, n_codes)
    for workers in (1, 2):
        rows, vals, n_pos, mm, scored = score_and_select(g, emb, k, workers=workers, index=index,
                                                         return_scored=True)
        assert mm == m and scored < m // 2                          # the pruning did happen
        assert torch.equal(rows, ref[0]) and torch.equal(vals, ref[1]) and torch.equal(n_pos, ref[2])
    full = score_and_select(g, emb, k)                        # no index: every row
    assert all(torch.equal(a, b) for a, b in zip(full[:3], ref, strict=True))


def test_pruning_skipped_when_a_threshold_is_not_positive():
    """Rows without live slots score 0 and are in no posting list: with a threshold <= 0 every row is
    scored (here most scores are negative, so the 5000th best is <= 0)."""
    rng = np.random.default_rng(5)
    m, n_codes, d = 70_000, 400, 8
    idx, w = _field(rng, m, 2, n_codes)
    codebook = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((n_codes, d)).astype(np.float32)), dim=-1)
    codebook[:, 0] = -1.0  # every entry points away from the query
    codebook = torch.nn.functional.normalize(codebook, dim=-1)
    g = types.SimpleNamespace(features=None, sem_idx=idx, sem_w=w, codebook=codebook)
    emb = torch.zeros(2, d)
    emb[:, 0] = 1.0
    entry = semantics.codebook_similarity(torch.arange(n_codes, dtype=torch.int32)[:, None], torch.ones(n_codes, 1),
                                          codebook, emb)
    ref = select_top(kernels.sparse_weighted_sum(idx, w, entry), 5000)
    rows, vals, n_pos, mm, scored = score_and_select(g, emb, 5000, index=EntryIndex.build(idx, w, n_codes),
                                                     return_scored=True)
    assert scored == m
    assert torch.equal(rows, ref[0]) and torch.equal(vals, ref[1])
    assert (rows[0] >= 0).all() and (vals[0] == 0).any()           # Gaussians without semantics made the top


def test_cache_rebuilds_the_index_when_the_map_changes():
    rng = np.random.default_rng(9)
    m, n_codes, d = 100_000, 2000, 16
    idx, w = _field(rng, m, 3, n_codes)
    codebook = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((n_codes, d)).astype(np.float32)), dim=-1)
    g = types.SimpleNamespace(features=None, sem_idx=idx, sem_w=w, codebook=codebook,
                              means=torch.from_numpy(rng.standard_normal((m, 3)).astype(np.float32)))
    cache, revision = SearchCache(), 0
    emb = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((2, d)).astype(np.float32)), dim=-1)

    def reference():
        entry = semantics.codebook_similarity(torch.arange(n_codes, dtype=torch.int32)[:, None],
                                              torch.ones(n_codes, 1), codebook, emb)
        return select_top(kernels.sparse_weighted_sum(idx, w, entry), 50)

    res = search(g, emb, 50, revision=revision, cache=cache)   # a new revision: every row (index at its 2nd search)
    assert res.rows_scored == m and cache.index is None
    res = search(g, emb, 50, revision=revision, cache=cache)
    assert res.rows_scored < m and cache.index is not None
    np.testing.assert_array_equal(res.rows.numpy(), reference()[0].numpy())
    # the best rows move elsewhere in place (as fusion rewrites caches); the revision says so
    best = res.rows.reshape(-1)
    w[best] = 0.0
    idx[:100] = int(res.rows[0, 0] % n_codes)
    w[:100, 0] = 1.0
    revision += 1
    for full in (True, False):   # the old index is dropped at once, a new one built at the next search
        res = search(g, emb, 50, revision=revision, cache=cache)
        assert (res.rows_scored == m) == full and (cache.index is None) == full
        np.testing.assert_array_equal(res.rows.numpy(), reference()[0].numpy())
        np.testing.assert_array_equal(res.scores.numpy(), reference()[1].numpy())
        assert torch.equal(res.xyz, g.means[res.rows])


def test_answers_are_the_same_with_and_without_the_index():
    """use_index=False scores every Gaussian; the answers (rows, scores, centres, positives) do not change."""
    rng = np.random.default_rng(11)
    m, n_codes, d, group = 120_000, 1500, 16, 10
    idx, w = _field(rng, m, 4, n_codes, torch.float16, group=group)
    centres = rng.standard_normal((n_codes // group, d)).astype(np.float32)
    views = np.repeat(centres, group, axis=0) + 0.3 * rng.standard_normal((n_codes, d)).astype(np.float32)
    g = types.SimpleNamespace(features=None, sem_idx=idx, sem_w=w,
                              codebook=torch.nn.functional.normalize(torch.from_numpy(views), dim=-1).half(),
                              means=torch.from_numpy(0.2 * rng.standard_normal((m, 3)).astype(np.float32)))
    emb = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((3, d)).astype(np.float32)), dim=-1)
    results = []
    for use_index in (True, False):
        cache = SearchCache()
        search(g, emb, 5000, revision=0, cache=cache, use_index=use_index)  # the index is built at the 2nd search
        results.append(search(g, emb, 5000, revision=0, cache=cache, use_index=use_index, boxes=3))
        assert (cache.index is not None) == use_index
    on, off = results
    assert on.rows_scored < m == off.rows_scored
    for name in ("rows", "scores", "xyz", "n_pos"):
        assert torch.equal(getattr(on, name), getattr(off, name)), name
    assert on.boxes == off.boxes and all(on.boxes)
    # no cache at all: no index, the same answer
    bare = search(g, emb, 5000)
    assert bare.rows_scored == m and torch.equal(bare.rows, on.rows) and torch.equal(bare.scores, on.scores)


def test_an_index_that_never_prunes_is_paused_then_tried_again():
    """Queries whose hot entries cover most of the map get no help from the index: after
    INDEX_EVIDENCE searches without pruning it is dropped and not rebuilt for INDEX_PAUSE map revisions
    (answers unchanged), then built again; an index that prunes keeps being rebuilt."""
    rng = np.random.default_rng(12)
    m, n_codes, d = 80_000, 600, 16
    idx, w = _field(rng, m, 5, n_codes)                          # random entries: every query is broad
    g = types.SimpleNamespace(features=None, sem_idx=idx, sem_w=w,
                              codebook=torch.nn.functional.normalize(torch.randn(n_codes, d), dim=-1),
                              means=torch.zeros(m, 3))
    cache, revision = SearchCache(), 0
    emb = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((6, d)).astype(np.float32)), dim=-1)
    ref = search(g, emb, 5000, revision=revision, cache=cache)     # first search of the revision: no index
    for _ in range(search_topk.INDEX_EVIDENCE - 1):
        assert search(g, emb, 5000, revision=revision, cache=cache).rows_scored == m  # there, never prunes
        assert cache.index is not None and cache.nbytes > 4 * m
    search(g, emb, 5000, revision=revision, cache=cache)
    assert cache.index is None and cache.nbytes < 4 * m            # judged useless: dropped at once
    for _ in range(search_topk.INDEX_PAUSE):
        revision += 1
        for _ in range(2):
            res = search(g, emb, 5000, revision=revision, cache=cache)
            assert cache.index is None                             # paused: nothing built
            assert torch.equal(res.rows, ref.rows) and torch.equal(res.scores, ref.scores)
    revision += 1
    search(g, emb, 5000, revision=revision, cache=cache)
    search(g, emb, 5000, revision=revision, cache=cache)
    assert cache.index is not None                                 # tried again
    # a query that prunes: the index stays
    narrow = SearchCache()
    search(g, emb[:1], 10, revision=revision, cache=narrow)
    for _ in range(search_topk.INDEX_EVIDENCE):
        assert search(g, emb[:1], 10, revision=revision, cache=narrow).rows_scored < m
    revision += 1
    search(g, emb[:1], 10, revision=revision, cache=narrow)
    search(g, emb[:1], 10, revision=revision, cache=narrow)
    assert narrow.index is not None


def test_positive_count_is_the_same_from_numpy_and_torch():
    """The estimated positive count: numpy samples (the CPU search) and torch samples (other devices) give the
    same integers, ties at .5 included."""
    from embodiedsplat.search import positive_count

    rng = np.random.default_rng(21)
    for n, q, m in ((16384, 15, 1_387_340), (3, 2, 7), (1, 4, 10**9)):
        s = rng.standard_normal((n, q)).astype(np.float32)
        s[rng.random((n, q)) < 0.1] = 0.0                          # zero is not positive
        a, b = positive_count(s, m), positive_count(torch.from_numpy(s), m)
        assert a.dtype == b.dtype == torch.int64 and torch.equal(a, b)
        assert int(a[0]) == (int((s[:, 0] > 0).sum()) * m + n // 2) // n


def test_the_cpu_search_runs_no_parallel_region_in_the_callers_thread():
    """A server's request thread keeps torch at one thread: the search's sample and scoring run on serial
    kernels (a numba parallel kernel would raise the thread's OpenMP count, hence torch's, to every core),
    and the sampled scores are those of sparse_weighted_sum, bit for bit."""
    rng = np.random.default_rng(22)
    m, n_codes, d = 200_000, 800, 16
    idx, w = _field(rng, m, 4, n_codes)
    g = types.SimpleNamespace(features=None, sem_idx=idx, sem_w=w, means=torch.zeros(m, 3),
                              codebook=torch.nn.functional.normalize(torch.randn(n_codes, d), dim=-1))
    emb = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((3, d)).astype(np.float32)), dim=-1)
    entry = semantics.entry_similarity(g.codebook, emb)
    step = m // 16384
    ref = kernels.sparse_weighted_sum(idx, w, entry, row_ids=torch.arange(0, m, step)).numpy()
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        got = search_topk._sample_scores(g, entry, m, step)
        res = search(g, emb, 100)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    assert np.array_equal(got.view(np.int32), ref.view(np.int32))
    full = select_top(kernels.sparse_weighted_sum(idx, w, entry), 100)
    assert torch.equal(res.rows, full[0]) and torch.equal(res.scores, full[1]) and torch.equal(res.n_pos, full[2])
