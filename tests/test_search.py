"""OnlineMapper.top_k: exact against a full sort of the mapper's own scores and a float64 reference,
on maps built by the engine (ties, multi-slot caches, sampled thresholds, the entry index, dense mode)."""

from __future__ import annotations

import types

import numpy as np
import pytest
import torch

from embodiedsplat import Frame, Intrinsics, MapConfig, OnlineMapper
from embodiedsplat.errors import EmbeddingSpaceError, SearchError
from embodiedsplat.search import TopK, search


def build_map(seed: int, frames: int, size: int, stride: int = 2, mode: str = "sparse", dim: int = 16,
              instances: int = 24, prototypes: int = 6, wdtype: str = "float32") -> OnlineMapper:
    """A mapper fed ``frames`` overlapping views of a wavy wall. Instance features are drawn from
    ``prototypes`` vectors (many instances share one: exact score ties among Gaussians holding one
    entry); overlapping views fuse, so Gaussians hold several cache slots; some pixels have no
    instance (Gaussians without semantics)."""
    rng = np.random.default_rng(seed)
    cfg = MapConfig(keyframe_distance=0.01, stride=stride, semantic_mode=mode, semantic_weight_dtype=wdtype,
                    keep_keyframe_depth=False)
    mapper = OnlineMapper(cfg)
    protos = rng.standard_normal((prototypes, dim)).astype(np.float32)
    yy, xx = np.mgrid[0:size, 0:size]
    block = max(2, size // 6)
    for f in range(frames):
        depth = (2.0 + 0.2 * np.sin(xx / 7.0) * np.cos(yy / 5.0) + 0.002 * rng.standard_normal((size, size)))
        blocks = rng.integers(-1, instances, (size // block + 1, size // block + 1))   # -1: no instance
        ids = blocks[yy // block, xx // block]
        feats = protos[rng.integers(0, prototypes, instances)]
        last = f == frames - 1      # a view of its own, prototypes only: single-entry Gaussians, exact ties
        if not last:
            feats = feats + (rng.random((instances, 1)) < 0.5) * 0.3 * rng.standard_normal((instances, dim))
        pose = np.eye(4)
        pose[0, 3] = 0.03 * f + 6.0 * last                       # the others overlap: multi-slot caches
        frame = Frame(np.full((size, size, 3), 120, np.uint8), depth.astype(np.float32),
                      Intrinsics(size * 0.9, size * 0.9, size / 2, size / 2), pose,
                      instance_ids=ids.astype(np.int64), instance_features=feats.astype(np.float32))
        mapper.add_frame(frame)
    return mapper


def unit(rng, q, d=16, towards=None):
    e = rng.standard_normal((q, d)).astype(np.float32)
    if towards is not None:
        e = e * 0.2 + towards
    return torch.nn.functional.normalize(torch.from_numpy(e.astype(np.float32)), dim=-1)


def full_sort(scores: torch.Tensor, k: int) -> torch.Tensor:
    """[M, Q] scores -> [Q, min(k, M)] rows: score descending (in float64), then Gaussian id ascending."""
    s = scores.double().T                                         # [Q, M]
    order = torch.sort(-s, dim=1, stable=True).indices            # stable: equal scores keep id order
    return order[:, :k]


def float64_scores(mapper: OnlineMapper, emb: torch.Tensor) -> torch.Tensor:
    """[M, Q] float64 scores computed from the map's fields, independently of the engine's kernels."""
    g = mapper.gaussians()
    t = emb.double() / emb.double().norm(dim=1, keepdim=True)
    if g.features is not None:
        f = g.features.double()
        return (f @ t.T) / f.norm(dim=1, keepdim=True).clamp_min(1e-12)
    cos = g.codebook.double() @ t.T                               # [K, Q]
    w = g.sem_w.double().clamp_min(0)
    live = g.sem_w > 0
    entry = cos[torch.where(live, g.sem_idx.long(), 0)]           # [M, S, Q]
    num = (entry * w[..., None]).sum(1)
    den = w.sum(1, keepdim=True)
    return torch.where(den > 0, num / den.clamp_min(1e-300), 0.0)


def check_exact(mapper: OnlineMapper, res: TopK, emb: torch.Tensor, k: int) -> None:
    """rows / scores / centres = a full sort of mapper.query (on >= 2 columns, as documented), and the
    scores agree with the float64 reference (the ranking is right up to float32 rounding)."""
    q = len(emb)
    scores = mapper.query(torch.cat([emb, emb]) if q == 1 else emb)[:, :q]   # [M, Q] float32
    m = scores.shape[0]
    kk = min(k, m)
    assert res.rows.shape == res.scores.shape == (q, kk) and res.xyz.shape == (q, kk, 3)
    assert res.num_gaussians == m and res.rows.dtype == torch.int64 and res.scores.dtype == torch.float32
    ref = full_sort(scores, kk)
    assert torch.equal(res.rows, ref)
    assert torch.equal(res.scores, torch.gather(scores.T, 1, ref))
    assert torch.equal(res.xyz, mapper.gaussians().means[ref])
    s64 = float64_scores(mapper, emb)
    np.testing.assert_allclose(res.scores.double().numpy(), torch.gather(s64.T, 1, ref).numpy(), atol=2e-6)
    if 0 < kk < m:  # nothing left out scores clearly better than the last row kept (float64)
        kth = res.scores[:, -1].double()
        outside = s64.T.clone()
        outside.scatter_(1, ref, -np.inf)
        assert bool((outside.max(1).values <= kth + 2e-6).all())
    exact_pos = (scores > 0).sum(0)
    if m < 32768:
        assert torch.equal(res.n_pos, exact_pos)
    else:  # estimated from the row sample: close
        assert bool(((res.n_pos - exact_pos).abs() <= 0.03 * m).all())


@pytest.fixture(scope="module")
def small_map():
    return build_map(0, frames=3, size=64)


@pytest.fixture(scope="module")
def large_map():
    """>= 2 * SAMPLE_ROWS Gaussians: sampled thresholds, the fused pass and the entry index."""
    m = build_map(1, frames=3, size=160, stride=1, instances=60, prototypes=12, wdtype="float16")
    assert len(m) >= 32768
    return m


def test_small_map_has_ties_and_multi_slot_caches(small_map):
    g = small_map.gaussians()
    assert int(((g.sem_w > 0).sum(1) >= 2).sum()) > 50            # fused Gaussians hold several entries
    scores = small_map.query(unit(np.random.default_rng(0), 2))
    _, counts = torch.unique(scores[:, 0], return_counts=True)
    assert int(counts[counts > 1].sum()) > len(scores) // 4       # many exact ties


@pytest.mark.parametrize("q", [1, 2, 5])
@pytest.mark.parametrize("k", [0, 1, 17, 500, 10**6])             # 10**6 > M: every Gaussian, ranked
def test_top_k_equals_full_sort(small_map, q, k):
    emb = unit(np.random.default_rng(q * 1000 + k % 997), q)
    check_exact(small_map, small_map.top_k(emb, k), emb, k)


def test_top_k_on_a_large_map_with_and_without_the_index(large_map):
    """The first search of a revision scores every row; from the second on the entry index prunes
    (narrow queries: near one codebook entry); the answers are identical and exact."""
    rng = np.random.default_rng(3)
    cb = large_map.gaussians().codebook.float().numpy()
    emb = unit(rng, 3, towards=cb[rng.integers(0, len(cb), 3)])
    m = len(large_map)
    first = large_map.top_k(emb, 200)
    second = large_map.top_k(emb, 200)
    assert first.rows_scored == m and second.rows_scored < m       # the index was built and pruned
    assert large_map.search_cache_bytes() > 0
    bare = large_map.top_k(emb, 200, use_index=False)
    assert bare.rows_scored == m
    for res in (first, second, bare):
        check_exact(large_map, res, emb, 200)
        assert torch.equal(res.rows, second.rows) and torch.equal(res.n_pos, second.n_pos)
    lone = large_map.top_k(emb[1], 5000)                            # one query, many rows: the box candidates
    check_exact(large_map, lone, emb[1:2], 5000)


def test_cache_invalidates_when_the_map_changes():
    mapper = build_map(5, frames=2, size=160, stride=1, instances=60, prototypes=12)
    rng = np.random.default_rng(5)
    cb = mapper.gaussians().codebook.float().numpy()
    emb = unit(rng, 2, towards=cb[rng.integers(0, len(cb), 2)])
    mapper.top_k(emb, 50)
    assert mapper.top_k(emb, 50).rows_scored < len(mapper)         # an index for this revision
    revision = mapper.revision
    pose = np.eye(4)
    pose[0, 3] = 0.5
    ids = np.zeros((160, 160), np.int64)
    mapper.add_frame(Frame(np.full((160, 160, 3), 90, np.uint8), np.full((160, 160), 1.5, np.float32),
                           Intrinsics(144.0, 144.0, 80.0, 80.0), pose, instance_ids=ids,
                           instance_features=torch.from_numpy(cb[:1]) + 0.01))
    assert mapper.revision > revision
    res = mapper.top_k(emb, 50)
    assert res.rows_scored == len(mapper)                           # the old index is not used on the new map
    check_exact(mapper, res, emb, 50)
    res = mapper.top_k(emb, 50)                                     # a new index for the new revision
    assert res.rows_scored < len(mapper)
    check_exact(mapper, res, emb, 50)


def test_dense_mode_equals_full_sort():
    mapper = build_map(7, frames=3, size=48, mode="dense")
    assert mapper.gaussians().features is not None
    rng = np.random.default_rng(7)
    for q, k in ((1, 30), (3, 10**5)):
        emb = unit(rng, q)
        res = mapper.top_k(emb, k)
        check_exact(mapper, res, emb, k)
        assert res.rows_scored == len(mapper)


def test_one_gaussian_and_empty_maps():
    mapper = OnlineMapper(MapConfig(stride=2))
    with pytest.raises(EmbeddingSpaceError):                        # no semantics yet: as query()
        mapper.top_k(torch.ones(4), 3)
    mapper.add_frame(Frame(np.zeros((2, 2, 3), np.uint8), np.full((2, 2), 1.0, np.float32),
                           Intrinsics(2.0, 2.0, 1.0, 1.0), np.eye(4), instance_ids=np.zeros((2, 2), np.int64),
                           instance_features=np.eye(1, 4, dtype=np.float32)))
    assert len(mapper) == 1
    res = mapper.top_k(torch.tensor([[1.0, 0, 0, 0], [0, 1.0, 0, 0]]), 5)
    assert res.rows.tolist() == [[0], [0]] and res.scores.tolist() == [[1.0], [0.0]]
    assert res.n_pos.tolist() == [1, 0]
    # a map with a codebook and no Gaussians (as a view): empty answers of the right shapes
    g = mapper.gaussians()
    empty = types.SimpleNamespace(features=None, means=g.means[:0], sem_idx=g.sem_idx[:0], sem_w=g.sem_w[:0],
                                  codebook=g.codebook)
    res = search(empty, torch.ones(3, 4), 7, boxes=2)
    assert res.rows.shape == (3, 0) and res.xyz.shape == (3, 0, 3) and res.num_gaussians == 0
    assert res.n_pos.tolist() == [0, 0, 0] and res.boxes == [[], [], []]


def test_boxes_are_those_of_the_best_candidates(small_map):
    from embodiedsplat.search import BOX_MAX_POINTS, boxes_of_points, candidate_count

    emb = unit(np.random.default_rng(9), 2)
    res = small_map.top_k(emb, 5, boxes=3)
    wide = small_map.top_k(emb, BOX_MAX_POINTS)
    assert torch.equal(res.rows, wide.rows[:, :5])
    for c in range(2):
        kb = candidate_count(int(wide.n_pos[c]))
        assert res.boxes[c] == boxes_of_points(wide.xyz[c, :kb].numpy(), wide.scores[c, :kb].numpy(), 3)
    assert any(res.boxes)


@pytest.mark.parametrize("bad,field", [
    ("text", "embeddings"), (torch.ones(2, 3, 4), "embeddings"), (torch.ones(0, 16), "embeddings"),
    (torch.full((1, 16), float("nan")), "embeddings"), (torch.ones(2, 16, dtype=torch.int64), "embeddings"),
])
def test_bad_embeddings_are_search_errors(small_map, bad, field):
    with pytest.raises(SearchError) as err:
        small_map.top_k(bad, 3)
    assert err.value.field == field


def test_bad_k_and_dimension(small_map):
    for k in (-1, 2.5, True):
        with pytest.raises(SearchError, match="^k:"):
            small_map.top_k(torch.ones(16), k)
    with pytest.raises(SearchError, match="^boxes:"):
        small_map.top_k(torch.ones(16), 3, boxes=-2)
    with pytest.raises(EmbeddingSpaceError):
        small_map.top_k(torch.ones(2, 15), 3)


def test_top_k_is_documented_and_its_example_runs():
    import doctest

    doc = OnlineMapper.top_k.__doc__
    for word in ("Args:", "Returns:", "[Q, k']", "tie", ">>>"):
        assert word in doc
    test = doctest.DocTestParser().get_doctest(doc, {}, "OnlineMapper.top_k", None, 0)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    runner.run(test)
    assert runner.summarize(verbose=False) == (0, len(test.examples)) and len(test.examples) >= 5
