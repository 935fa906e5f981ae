"""The quantised sparse field (semantic_weight_dtype="uint8"): rounding, fusion, queries, state."""

from __future__ import annotations

import pytest
import torch

from embodiedsplat import MapConfig, OnlineMapper, kernels, quantized, semantics
from embodiedsplat._quantized_numba import quantize_weights_numba, update_quantized_numba
from embodiedsplat.errors import SparseFieldError
from embodiedsplat.fields import SparseField


def _random_caches(m: int, s: int, gen: torch.Generator) -> torch.Tensor:
    """[m, s] float32 raw weights sorted descending, some dead slots, a wide dynamic range."""
    w = torch.rand((m, s), generator=gen, dtype=torch.float64) ** 6 + 1e-7
    dead = torch.rand((m, s), generator=gen) < 0.25
    w = torch.where(dead, 0.0, w)
    w[: m // 50] = 0.0                                            # rows without semantics
    return w.sort(1, descending=True).values.float()


def _share_l1(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """[P, S] quantised weights, [P, S] float64 exact shares -> [P] float64 sum_j |q_j / sum q - p_j|."""
    qd = q.double()
    return (qd / qd.sum(1, keepdim=True).clamp_min(1e-300) - p).abs().sum(1)


def test_quantised_rows_are_max_scaled_and_their_shares_the_nearest_of_the_candidate_scales():
    gen = torch.Generator().manual_seed(0)
    w = _random_caches(20_000, 5, gen)
    q = quantized.quantize_weights(w)
    live_rows = (w > 0).any(1)
    top = q.amax(1)
    assert bool(((top >= 128) & (top <= 255))[live_rows].all()) and bool((q[~live_rows] == 0).all())
    assert bool((q[:, :-1] >= q[:, 1:]).all())                     # still sorted descending
    assert bool((q[w == 0] == 0).all())                            # dead stays dead
    assert torch.equal(quantize_weights_numba(w), q)               # numba kernel: the same bits
    # float64 reference: round every slot at each candidate scale, keep the best L1 share error
    wd = w.double()
    p = wd / wd.sum(1, keepdim=True).clamp_min(1e-300)
    p0 = p.amax(1, keepdim=True).clamp_min(1e-300)
    cand = [torch.where(wd > 0, torch.floor(p * (float(c) / p0) + 0.5), 0.0) for c in quantized.CANDIDATES]
    errs = torch.stack([_share_l1(c, p) for c in cand], 1)                       # [P, 32]
    got = _share_l1(q, p)
    assert float((got - errs.min(1).values)[live_rows].max()) <= 1e-6              # the best candidate
    assert bool((got[live_rows] <= errs[live_rows, 0] + 1e-6).all())              # never worse than f = 1
    ratio = 255 * wd / wd.amax(1, keepdim=True).clamp_min(1e-300)
    assert float((cand[0] - ratio)[live_rows].abs().max()) <= 0.5 + 1e-9          # f = 1: half a step per slot
    # the old fixed total of 255 (largest remainder) is worse on average than the free denominator
    share255 = 255 * p
    low = share255.floor()
    assert float(got[live_rows].mean()) < float(_share_l1(low, p)[live_rows].mean())


def _awkward_rows(m: int, s: int, gen: torch.Generator) -> torch.Tensor:
    """[m, s] float32 rows that the vectorised rounding must treat exactly as the reference: ties
    (equal weights, equal candidates' errors), dead slots anywhere (also between live ones), rows of
    every live count, zero and negative totals, one live slot, and weights from 1e-30 to 1e30."""
    w = torch.rand((m, s), generator=gen, dtype=torch.float64)
    kind = torch.randint(0, 8, (m,), generator=gen)
    w = torch.where((kind == 0)[:, None], torch.randint(1, 4, (m, s), generator=gen).double(), w)   # ties
    w = torch.where((kind == 1)[:, None], w ** 12, w)                                           # wide range
    w = torch.where((kind == 2)[:, None], w * 1e-30, w)
    w = torch.where((kind == 3)[:, None], w * 1e30, w)
    live = torch.rand((m, s), generator=gen) < torch.rand((m, 1), generator=gen)                # any live count
    w = torch.where(live, w, 0.0)
    w[kind == 4] = 0.0                                                                          # zero total
    w[kind == 5, 1:] = 0.0                                                                      # one live slot
    w[kind == 6, -1] = -w[kind == 6, 0]                                                         # negative weight
    w = w.float()
    sort = kind != 7                                                                            # 1/8 unsorted
    w[sort] = w[sort].sort(1, descending=True).values
    return w


@pytest.mark.parametrize("s", [1, 2, 5, 8, 11])
def test_numba_rounding_is_the_torch_reference_bit_for_bit_on_awkward_rows(s):
    gen = torch.Generator().manual_seed(10 + s)
    w = _awkward_rows(3_000, s, gen)                    # > 5 live slots (s = 8, 11): the generic kernel
    q = quantized.quantize_weights(w)
    assert torch.equal(quantize_weights_numba(w), q)
    assert bool((q[w.float().sum(1) <= 0] == 0).all())          # zero / negative total: no live slot
    one = ((w > 0).sum(1) == 1) & (w.sum(1) > 0)
    assert bool((q[one].amax(1) == 255).all())                  # one live slot: all 255 of it


def _fuse_numba_and_torch(state, gi, entry, wl, wg) -> list[torch.Tensor]:
    """The fusion of (idx, q, scale) ``state`` by the numba kernel and by the torch reference, on copies:
    asserts the two are bit-identical and returns the numba result."""
    a = [t.clone() for t in state]
    b = [t.clone() for t in state]
    update_quantized_numba(*a, gi, entry, wl, wg)
    quantized.fuse_torch(*b, gi, entry, wl, wg, semantics.update_sparse_caches)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    return a


def test_quantised_fusion_numba_is_the_torch_reference_on_rows_of_every_live_count():
    gen = torch.Generator().manual_seed(12)
    m, s, k = 6_000, 5, 400
    w = _awkward_rows(m, s, gen)
    w = torch.where(w > 0, w, 0.0).clamp_max(100.0)              # stored rows: no negative weights, U finite
    w = w.sort(1, descending=True).values
    conf = 0.05 + torch.rand(m, generator=gen)
    q0 = quantized.quantize_weights(w)
    idx0 = torch.where(q0 > 0, torch.randint(0, k, (m, s), generator=gen), 0).to(torch.int16)
    scale0 = (w.sum(1) * conf).half()
    for p in (1, 127, 128, 129, 5_000):                           # partial and full blocks of 128 rows
        gi = torch.randperm(m, generator=gen)[:p]
        entry = torch.where(torch.rand(p, generator=gen) < 0.1, -1, torch.randint(0, k, (p,), generator=gen))
        wl = torch.where(torch.rand(p, generator=gen) < 0.1, conf[gi], 0.05 + 0.95 * torch.rand(p, generator=gen))
        wg = conf[gi].clone()                                     # (wl == wg: new weight ties a carried one)
        a = _fuse_numba_and_torch((idx0, q0, scale0), gi, entry, wl, wg)
        rest = torch.ones(m, dtype=torch.bool)
        rest[gi] = False
        assert torch.equal(a[1][rest], q0[rest]) and torch.equal(a[0][rest], idx0[rest])   # other rows untouched


def test_score_error_is_within_the_row_bound_and_2e_3_on_random_unit_features():
    gen = torch.Generator().manual_seed(1)
    m, s, k, d = 50_000, 5, 2_000, 768
    w = _random_caches(m, s, gen)
    idx = torch.randint(0, k, (m, s), generator=gen, dtype=torch.int32)
    codebook = torch.nn.functional.normalize(torch.randn((k, d), generator=gen, dtype=torch.float64), dim=1)
    text = torch.nn.functional.normalize(torch.randn((4, d), generator=gen, dtype=torch.float64), dim=1)
    e = codebook @ text.T                                          # [K, 4] float64
    share = w.double() / w.double().sum(1, keepdim=True).clamp_min(1e-300)
    exact = torch.einsum("ms,msq->mq", share, e[idx.long()])       # float64 reference scores
    q = quantized.quantize_weights(w)
    got = kernels.sparse_weighted_sum(idx.to(torch.int16), q, e.float())
    err = (got.double() - exact).abs()
    live = w > 0
    spread = torch.where(live[:, :, None], e[idx.long()], float("nan"))
    rng = (spread.nan_to_num(-2).amax(1) - spread.nan_to_num(2).amin(1)).clamp_min(0)   # [M, 4]
    bound = _share_l1(q, share)[:, None] / 2 * rng + 1e-6
    assert bool((err <= bound).all())
    assert float(err.max()) <= 2e-3


def test_quantised_fusion_numba_and_torch_agree_bit_for_bit_and_follow_algorithm_1():
    gen = torch.Generator().manual_seed(2)
    m, s, k, p = 4_000, 5, 300, 3_000
    w = _random_caches(m, s, gen)
    conf = 0.05 + torch.rand(m, generator=gen)                     # omega_g
    q0 = quantized.quantize_weights(w)
    idx0 = torch.where(q0 > 0, torch.randint(0, k, (m, s), generator=gen), 0).to(torch.int16)
    scale0 = (w.sum(1) * conf).half()                              # U = T * omega_g
    gi = torch.randperm(m, generator=gen)[:p]
    entry = torch.where(torch.rand(p, generator=gen) < 0.2, -1, torch.randint(0, k, (p,), generator=gen))
    wl = 0.05 + 0.95 * torch.rand(p, generator=gen)
    wg = conf[gi].clone()
    a = _fuse_numba_and_torch((idx0, q0, scale0), gi, entry, wl, wg)
    # against float Algorithm 1 on the dequantised caches: the same ids where the weights are not
    # near-tied, weights within one step of the float shares
    raw = quantized.dequantize(q0[gi], scale0[gi], wg)
    zeros = torch.zeros((p, 1))
    ref_idx, ref_w = semantics.update_sparse_caches(torch.cat([idx0[gi].long(), zeros.long()], 1),
                                                    torch.cat([raw, zeros], 1), wg, entry, wl, wl)
    ref_share = ref_w[:, :s].double() / ref_w[:, :s].double().sum(1, keepdim=True).clamp_min(1e-300)
    has = entry >= 0
    got_q = a[1][gi]
    assert float(_share_l1(got_q[has], ref_share[has]).max()) <= 0.02          # 8-bit shares of the float result
    assert torch.equal(got_q[has], quantized.quantize_weights(ref_w[:, :s])[has])  # one rounding of the float result
    alive = got_q > 0
    assert bool((a[0][gi][has & alive.any(1)][alive[has & alive.any(1)]].long()
                 == ref_idx[:, :s][has & alive.any(1)][alive[has & alive.any(1)]]).float().mean() > 0.999)
    assert torch.equal(a[1][gi][~has], q0[gi][~has])              # no instance: weights unchanged, U grows
    grown = (scale0[gi].float() * ((wl + wg) / wg)).half()        # U * omega_g' / omega_g
    assert torch.equal(a[2][gi][~has], grown[~has])


@pytest.fixture(scope="module")
def scene_frames(tmp_path_factory):
    from embodiedsplat.datasets import ScanNetDataset
    from embodiedsplat.synthetic import SceneSpec, generate_scene
    from embodiedsplat.synthetic.perception import Faults, SimulatedPerception

    g = generate_scene(tmp_path_factory.mktemp("scene") / "s", SceneSpec(seed=3, n_frames=10))
    perception = SimulatedPerception(g.root, Faults(), seed=0, device="cpu")
    return [perception.process(f) for f in ScanNetDataset(g.root)], perception


def test_a_quantised_map_scores_and_labels_like_the_float32_map(scene_frames):
    frames, perception = scene_frames
    maps = {}
    for dtype in ("float32", "uint8"):
        maps[dtype] = OnlineMapper(MapConfig(semantic_weight_dtype=dtype, keyframe_distance=0.01))
        for f in frames:
            maps[dtype].add_frame(f)
    ref, qm = maps["float32"], maps["uint8"]
    assert len(ref) == len(qm) and qm.sparse.sem_idx.dtype == torch.int16 and qm.sparse.sem_w.dtype == torch.uint8
    assert torch.equal(ref.gaussians().means, qm.gaussians().means)   # semantics never move geometry
    texts = perception.encode_text(["a chair", "a table", "a wall", "the floor", "a lamp", "a bed"])
    assert float((ref.query(texts) - qm.query(texts)).abs().max()) <= 2e-3
    classes = torch.nn.functional.normalize(torch.randn((20, texts.shape[1]), generator=torch.Generator().manual_seed(0)), dim=1)
    classes[:6] = texts
    la, _ = ref.classify(classes)
    lb, _ = qm.classify(classes)
    assert float((la == lb).float().mean()) >= 0.999
    top = qm.sparse.sem_w.amax(1)
    assert bool(((top >= 128) | (qm.sparse.sem_w.int().sum(1) == 0)).all())  # max-scaled live rows
    mem = qm.stats()["memory"]
    assert mem["sparse_field_bytes"] == len(qm) * 5 * (2 + 1) and mem["sparse_scale_bytes"] == len(qm) * 2


def test_a_quantised_state_round_trips_and_top_k_matches_query(scene_frames):
    frames, perception = scene_frames
    mapper = OnlineMapper(MapConfig(semantic_weight_dtype="uint8", codebook_dtype="float16", keyframe_distance=0.01))
    for f in frames[:5]:
        mapper.add_frame(f)
    back = OnlineMapper.from_state_dict(mapper.state_dict())
    for name in ("sem_idx", "sem_w", "sem_scale"):
        assert torch.equal(getattr(back.sparse, name), getattr(mapper.sparse, name))
    for f in frames[5:]:                                               # both go on fusing alike
        mapper.add_frame(f)
        back.add_frame(f)
    assert torch.equal(back.sparse.sem_w, mapper.sparse.sem_w) and torch.equal(back.sparse.sem_scale, mapper.sparse.sem_scale)
    texts = perception.encode_text(["a chair", "a table"])
    scores = mapper.query(texts)
    hit = mapper.top_k(texts, k=50)
    for c in range(2):  # ranking: score descending, then id ascending
        order = sorted(range(len(mapper)), key=lambda i: (-float(scores[i, c]), i))[:50]
        assert hit.rows[c].tolist() == order


def test_ids_widen_to_int32_when_the_codebook_outgrows_int16():
    cfg = MapConfig(semantic_weight_dtype="uint8")
    book = semantics.Codebook("cpu")
    field = SparseField(cfg, book, "cpu")
    book.append(torch.randn(quantized.INT16_IDS, 4))
    field.append(torch.tensor([0, quantized.INT16_IDS - 1, -1]), torch.tensor([0.5, 0.7, 0.9]))
    assert field.sem_idx.dtype == torch.int16
    book.append(torch.randn(2, 4))                                    # ids 32767, 32768 now exist
    field.fuse_pairs(torch.tensor([0]), torch.tensor([quantized.INT16_IDS + 1]), torch.tensor([0.8]), torch.tensor([0.5]))
    assert field.sem_idx.dtype == torch.int32
    assert field.sem_idx[0].tolist()[:2] in ([quantized.INT16_IDS + 1, 0], [0, quantized.INT16_IDS + 1])
    assert field.sem_idx[1, 0] == quantized.INT16_IDS - 1 and field.sem_w[2].sum() == 0


def test_query_out_writes_into_the_callers_buffer_and_checks_it(scene_frames):
    frames, perception = scene_frames
    mapper = OnlineMapper(MapConfig(keyframe_distance=0.01))
    for f in frames[:3]:
        mapper.add_frame(f)
    texts = perception.encode_text(["a chair", "a table", "a lamp"])
    buf = torch.full((len(mapper), 3), float("nan"))
    assert mapper.query(texts, out=buf) is buf and torch.equal(buf, mapper.query(texts))
    one = torch.empty(len(mapper))
    assert torch.equal(mapper.query(texts[1], out=one), mapper.query(texts[1]))
    with pytest.raises(SparseFieldError):
        mapper.query(texts, out=torch.empty((len(mapper), 2)))
    with pytest.raises(SparseFieldError):
        mapper.query(texts, out=torch.empty((len(mapper), 3), dtype=torch.float64))


def test_half_codebook_similarity_matches_float64_and_does_not_depend_on_the_batch():
    gen = torch.Generator().manual_seed(4)
    cb = torch.nn.functional.normalize(torch.randn((1_000, 384), generator=gen), dim=1).half()
    t = torch.nn.functional.normalize(torch.randn((7, 384), generator=gen), dim=1)
    got = kernels.half_matmul_t(cb, t)
    ref = cb.double() @ t.double().T
    assert float((got.double() - ref).abs().max()) < 1e-5
    for c in range(7):
        assert torch.equal(kernels.half_matmul_t(cb, t[c : c + 1])[:, 0], got[:, c])


def test_a_finished_float_map_quantises_once_for_serving(scene_frames):
    frames, perception = scene_frames
    mapper = OnlineMapper(MapConfig(keyframe_distance=0.01))
    for f in frames:
        mapper.add_frame(f)
    served = OnlineMapper.from_state_dict(quantized.quantize_state(mapper.state_dict()))
    assert served.config.semantic_weight_dtype == "uint8" and served.sparse.sem_w.dtype == torch.uint8
    assert torch.equal(served.gaussians().means, mapper.gaussians().means)
    texts = perception.encode_text(["a chair", "a table", "a wall", "the floor"])
    assert float((served.query(texts) - mapper.query(texts)).abs().max()) <= 2e-3
    again = quantized.quantize_state(served.state_dict())
    assert torch.equal(again["store"]["sem_w"], served.sparse.sem_w)


def test_a_store_holds_its_capacity_and_says_so():
    from embodiedsplat.gaussians import GaussianStore

    store = GaussianStore({"sem_idx": ((5,), torch.int16), "sem_w": ((5,), torch.uint8)}, "cpu")
    store.append(sem_idx=torch.zeros((10, 5), dtype=torch.int16), sem_w=torch.ones((10, 5), dtype=torch.uint8))
    assert store.nbytes() == 10 * 5 * 3                      # live rows
    assert store.held_nbytes() == store.capacity * 5 * 3 and store.capacity >= 1024   # growth slack held too


def test_resident_bytes_count_every_buffer_the_map_holds(scene_frames):
    frames, perception = scene_frames
    m = OnlineMapper(MapConfig(semantic_weight_dtype="uint8", codebook_dtype="float16", keyframe_distance=0.01))
    for f in frames:
        m.add_frame(f)

    def held(*ts):
        return sum(t.numel() * t.element_size() for t in ts)

    buffers = held(*m.store.data.values(), *m.sparse.caches.data.values(), m.codebook._data,
                   *(v.depth for v in m.views))
    mem = m.stats()["memory"]
    live = held(*(m.store[n] for n in m.store.fields), *(m.sparse.caches[n] for n in m.sparse.caches.fields),
                m.codebook.features)
    assert mem["geometry_bytes"] + mem["semantic_bytes"] == live   # live rows: the engine's accounting
    assert m.search_cache_bytes() == 0 and m.resident_bytes() == buffers > live
    texts = perception.encode_text(["a chair", "a table"])
    for _ in range(2):                                             # the second search on a revision builds the index
        m.top_k(texts, k=5)
    assert m.search_cache_bytes() > 0 and m.resident_bytes() == buffers + m.search_cache_bytes()
    assert m.stats()["memory"] == mem                              # the stats count live rows only
