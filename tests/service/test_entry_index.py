"""The inverted entry index and the pruned query pass: same answers as scoring every row."""

from __future__ import annotations

import threading
import types

import numpy as np
import pytest
import torch
from embodiedsplat_server import regions
from embodiedsplat_server.batching import QueryBatcher, score_and_select
from embodiedsplat_server.entry_index import EntryIndex

from embodiedsplat import kernels, semantics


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
    ref = regions.select_top(kernels.sparse_weighted_sum(idx, w, entry), k)
    index = EntryIndex.build(idx, w, n_codes)
    for workers in (1, 2):
        rows, vals, n_pos, mm, scored = score_and_select(None, g, emb, k, workers=workers, index=index,
                                                         return_scored=True)
        assert mm == m and scored < m // 2                          # the pruning did happen
        assert torch.equal(rows, ref[0]) and torch.equal(vals, ref[1]) and torch.equal(n_pos, ref[2])
    full = score_and_select(None, g, emb, k)                        # no index: every row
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
    ref = regions.select_top(kernels.sparse_weighted_sum(idx, w, entry), 5000)
    rows, vals, n_pos, mm, scored = score_and_select(None, g, emb, 5000, index=EntryIndex.build(idx, w, n_codes),
                                                     return_scored=True)
    assert scored == m
    assert torch.equal(rows, ref[0]) and torch.equal(vals, ref[1])
    assert (rows[0] >= 0).all() and (vals[0] == 0).any()           # Gaussians without semantics made the top


class _Mapper:
    """The part of OnlineMapper the batcher uses, with a map that can change under it."""

    def __init__(self, g):
        self.g, self.revision = g, 0

    def gaussians(self):
        return self.g


def test_batcher_rebuilds_the_index_when_the_map_changes():
    rng = np.random.default_rng(9)
    m, n_codes, d = 100_000, 2000, 16
    idx, w = _field(rng, m, 3, n_codes)
    codebook = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((n_codes, d)).astype(np.float32)), dim=-1)
    g = types.SimpleNamespace(features=None, sem_idx=idx, sem_w=w, codebook=codebook,
                              means=torch.from_numpy(rng.standard_normal((m, 3)).astype(np.float32)))
    session = types.SimpleNamespace(lock=threading.Lock(), mapper=_Mapper(g))
    batcher = QueryBatcher(session)
    emb = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((2, d)).astype(np.float32)), dim=-1)

    def reference():
        entry = semantics.codebook_similarity(torch.arange(n_codes, dtype=torch.int32)[:, None],
                                              torch.ones(n_codes, 1), codebook, emb)
        return regions.select_top(kernels.sparse_weighted_sum(idx, w, entry), 50)

    job = batcher.run(emb, 50)   # a new map revision: every row (the index comes at its second batch)
    assert job.error is None and job.timings_ms["rows_scored"] == m
    job = batcher.run(emb, 50)
    assert job.error is None and job.timings_ms["rows_scored"] < m
    np.testing.assert_array_equal(job.rows, reference()[0].numpy())
    # the best rows move elsewhere in place (as fusion rewrites caches); the revision says so
    best = torch.from_numpy(job.rows.reshape(-1))
    w[best] = 0.0
    idx[:100] = int(job.rows[0, 0] % n_codes)
    w[:100, 0] = 1.0
    session.mapper.revision += 1
    for full in (True, False):   # the old index is dropped at once, a new one built at the next batch
        job = batcher.run(emb, 50)
        assert job.error is None and (job.timings_ms["rows_scored"] == m) == full
        np.testing.assert_array_equal(job.rows, reference()[0].numpy())
        np.testing.assert_array_equal(job.vals, reference()[1].numpy())


def test_batcher_answers_are_the_same_with_and_without_the_index():
    """--no-query-index scores every Gaussian; the answers (rows, scores, positives) do not change."""
    rng = np.random.default_rng(11)
    m, n_codes, d, group = 120_000, 1500, 16, 10
    idx, w = _field(rng, m, 4, n_codes, torch.float16, group=group)
    centres = rng.standard_normal((n_codes // group, d)).astype(np.float32)
    views = np.repeat(centres, group, axis=0) + 0.3 * rng.standard_normal((n_codes, d)).astype(np.float32)
    g = types.SimpleNamespace(features=None, sem_idx=idx, sem_w=w,
                              codebook=torch.nn.functional.normalize(torch.from_numpy(views), dim=-1).half(),
                              means=torch.from_numpy(rng.standard_normal((m, 3)).astype(np.float32)))
    emb = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((3, d)).astype(np.float32)), dim=-1)
    jobs = []
    for use_index in (True, False):
        session = types.SimpleNamespace(lock=threading.Lock(), mapper=_Mapper(g))
        batcher = QueryBatcher(session, use_index=use_index)
        batcher.run(emb, 5000)                                     # the index is built at the 2nd batch
        jobs.append(batcher.run(emb, 5000))
    on, off = jobs
    assert on.error is None and off.error is None
    assert on.timings_ms["rows_scored"] < m == off.timings_ms["rows_scored"]
    for name in ("rows", "vals", "xyz", "n_pos"):
        np.testing.assert_array_equal(getattr(on, name), getattr(off, name))


def test_an_index_that_never_prunes_is_paused_then_tried_again():
    """Queries whose hot entries cover most of the map get no help from the index: after
    INDEX_EVIDENCE batches without pruning it is dropped and not rebuilt for INDEX_PAUSE map revisions
    (answers unchanged), then built again; an index that prunes keeps being rebuilt."""
    from embodiedsplat_server import batching

    rng = np.random.default_rng(12)
    m, n_codes, d = 80_000, 600, 16
    idx, w = _field(rng, m, 5, n_codes)                          # random entries: every query is broad
    g = types.SimpleNamespace(features=None, sem_idx=idx, sem_w=w,
                              codebook=torch.nn.functional.normalize(torch.randn(n_codes, d), dim=-1),
                              means=torch.zeros(m, 3))
    mapper = _Mapper(g)
    batcher = QueryBatcher(types.SimpleNamespace(lock=threading.Lock(), mapper=mapper))
    emb = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((6, d)).astype(np.float32)), dim=-1)
    ref = batcher.run(emb, 5000)                                   # first batch of the revision: no index
    for _ in range(batching.INDEX_EVIDENCE - 1):
        assert batcher.run(emb, 5000).timings_ms["rows_scored"] == m  # the index is there but never prunes
        assert batcher._prepared[1] is not None and batcher.cache_bytes() > 4 * m
    batcher.run(emb, 5000)
    assert batcher._prepared[1] is None and batcher.cache_bytes() < 4 * m  # judged useless: dropped at once
    for _ in range(batching.INDEX_PAUSE):
        mapper.revision += 1
        for _ in range(2):
            job = batcher.run(emb, 5000)
            assert batcher._prepared[1] is None                    # paused: nothing built
            np.testing.assert_array_equal(job.rows, ref.rows)
            np.testing.assert_array_equal(job.vals, ref.vals)
    mapper.revision += 1
    batcher.run(emb, 5000)
    batcher.run(emb, 5000)
    assert batcher._prepared[1] is not None                        # tried again
    # a query that prunes: the index stays
    narrow = QueryBatcher(types.SimpleNamespace(lock=threading.Lock(), mapper=mapper))
    narrow.run(emb[:1], 10)
    for _ in range(batching.INDEX_EVIDENCE):
        assert narrow.run(emb[:1], 10).timings_ms["rows_scored"] < m
    mapper.revision += 1
    narrow.run(emb[:1], 10)
    narrow.run(emb[:1], 10)
    assert narrow._prepared[1] is not None
