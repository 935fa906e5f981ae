"""Backend equivalence of the ingest stages (numba vs the torch reference), order-independent.

Per stage on random inputs (ties included): local Gaussians, the pairing z-buffer, the geometry fusion
(eq. 2a/2b) and the sparse cache update (Algorithm 1). Then whole streams (a synthetic room, needing
no data, and the 7-Scenes sample when present) through two mappers, one per backend, compared by
matching Gaussians by position: the two backends round differently, so a near-tie in the z-buffer may
pair a local Gaussian with another global one; index-by-index comparison would shift after that.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from embodiedsplat import ConfigError, Frame, Intrinsics, MapConfig, OnlineMapper
from embodiedsplat.backends import resolve_backend
from embodiedsplat.fields import SparseField
from embodiedsplat.fusion import _GEOMETRY, fuse_pairs, nearest_per_cell, pair_with_map, zbuffer
from embodiedsplat.gaussians import GaussianStore, LocalGaussians, local_gaussians
from embodiedsplat.semantics import Codebook

K = Intrinsics(120.0, 118.0, 79.5, 59.5)
H, W = 120, 160


def random_frame(seed: int, with_ids: bool = True, holes: float = 0.1) -> Frame:
    """A tilted, bumpy plane with holes, random colours and block instances."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    depth = 1.5 + 0.004 * u + 0.003 * v + 0.05 * np.sin(u / 7.0) * np.cos(v / 5.0) + rng.normal(0, 0.002, (H, W))
    depth[rng.random((H, W)) < holes] = 0.0
    depth[:10, :20] = 12.0  # beyond depth_max: holes too
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    pose = np.eye(4)
    a = rng.uniform(-0.3, 0.3)
    pose[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    pose[:3, 3] = rng.uniform(-0.5, 0.5, 3)
    if not with_ids:
        return Frame(rgb, depth.astype(np.float32), K, pose)
    ids = (np.arange(H)[:, None] // 30) * 6 + np.arange(W)[None, :] // 30
    ids[rng.random((H, W)) < 0.05] = -1
    feats = torch.from_numpy(rng.normal(size=(int(ids.max()) + 1, 8)).astype(np.float32))
    return Frame(rgb, depth.astype(np.float32), K, pose, instance_ids=ids, instance_features=feats,
                 embedding_space="test")


# ---------------------------------------------------------------------------------------- stages
@pytest.mark.parametrize("stride", [1, 2, 3])
def test_local_gaussians_backends_agree(stride):
    f = random_frame(stride)
    cfg = MapConfig(stride=stride)
    a = local_gaussians(f, cfg, "cpu", backend="numba")
    b = local_gaussians(f, cfg, "cpu", backend="torch")
    # the valid cells are a function of the depth alone: the same cells in the same order
    assert a.grid == b.grid and torch.equal(a.cell, b.cell) and torch.equal(a.instance, b.instance)
    assert len(a) > 0.5 * a.grid[0] * a.grid[1]
    for name in ("means", "colors", "scales", "opacities", "confidence", "depth"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), atol=2e-5, rtol=1e-4, msg=name)
    assert float((a.quats * b.quats).sum(1).abs().min()) > 1 - 1e-5  # q and -q are one rotation


def test_backend_names_are_checked():
    f = random_frame(0)
    with pytest.raises(ConfigError, match="backend"):
        local_gaussians(f, MapConfig(), "cpu", backend="cuda-magic")
    with pytest.raises(ConfigError, match="backend"):
        OnlineMapper(MapConfig(), backend="fast")
    means = torch.zeros((3, 3), dtype=torch.float64)
    with pytest.raises(ConfigError, match="numba"):  # no float64 kernel
        zbuffer(means, torch.eye(4), K, (4, 4), 1, backend="numba")
    zmin, owner = zbuffer(means, torch.eye(4), K, (4, 4), 1, backend="auto")  # auto falls back to torch
    assert owner.shape == (16,)
    with pytest.raises(ConfigError, match="CPU"):  # checked before anything is allocated on the device
        OnlineMapper(MapConfig(device="cuda"), backend="numba")
    assert resolve_backend("auto", torch.device("cuda")) == "torch"
    assert resolve_backend("auto", torch.device("cpu")) == "numba"
    assert resolve_backend("auto", torch.device("cpu"), numba_fits=False) == "torch"


def _zbuffer_inputs(seed: int, n: int = 4000):
    """Random centres in front of an identity camera, plus exact duplicates (ties) at later ids."""
    g = torch.Generator().manual_seed(seed)
    xy = (torch.rand((n, 2), generator=g) - 0.5) * 2.0
    z = 1.0 + 3.0 * torch.rand((n, 1), generator=g)
    means = torch.cat([xy * z, z], 1)
    dup_src = torch.randperm(n, generator=g)[: n // 10]
    means = torch.cat([means, means[dup_src]], 0).contiguous()  # ids n.. copy earlier ones exactly
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, 3] = torch.tensor([0.01, -0.02, 0.0], dtype=torch.float64)
    return means, pose, dup_src


@pytest.mark.parametrize("seed", [0, 1])
def test_zbuffer_backends_agree_and_break_ties_to_the_largest_id(seed):
    means, pose, dup_src = _zbuffer_inputs(seed)
    grid, stride = (30, 40), 4
    za, oa = zbuffer(means, pose, K, grid, stride, backend="numba")
    zb, ob = zbuffer(means, pose, K, grid, stride, backend="torch")
    filled = ob >= 0
    assert torch.equal(oa >= 0, filled) and int(filled.sum()) > 0.5 * filled.numel()
    torch.testing.assert_close(za[filled], zb[filled], atol=1e-5, rtol=1e-6)
    # an owner may differ only where two depths are within rounding: then both sit at the minimum
    diff = filled & (oa != ob)
    if diff.any():
        za64 = (means[oa[diff]].double() - pose[:3, 3])[:, 2]
        zb64 = (means[ob[diff]].double() - pose[:3, 3])[:, 2]
        assert float((za64 - zb64).abs().max()) < 1e-5
    assert int(diff.sum()) <= max(2, filled.sum() // 200)
    # the tie rule: an exact duplicate has the same depth; the larger id (the copy) owns the cell
    n = means.shape[0] - dup_src.numel()
    for owner in (oa, ob):
        held = torch.isin(dup_src, owner[filled])  # an original with a copy never owns a cell: its copy does
        assert not held.any()
    copies_won = int((oa[filled] >= n).sum())
    assert copies_won > 0


def test_nearest_per_cell_tie_rule_is_order_independent():
    g = torch.Generator().manual_seed(3)
    cell = torch.randint(0, 50, (2000,), generator=g)
    z = torch.randint(1, 4, (2000,), generator=g).float()  # many exact ties
    gidx = torch.arange(2000)
    zmin, owner = nearest_per_cell(gidx, cell, z, 50)
    perm = torch.randperm(2000, generator=g)
    zmin2, owner2 = nearest_per_cell(gidx[perm], cell[perm], z[perm], 50)
    assert torch.equal(zmin, zmin2) and torch.equal(owner, owner2)
    for c in range(50):
        at = (cell == c) & (z == zmin[c])
        assert int(owner[c]) == int(gidx[at].max())


def _random_geometry(n: int, g: torch.Generator) -> dict[str, torch.Tensor]:
    q = torch.randn((n, 4), generator=g)
    return {
        "means": torch.randn((n, 3), generator=g),
        "colors": torch.rand((n, 3), generator=g),
        "scales": torch.rand((n, 3), generator=g) * 0.01,
        "quats": q / q.norm(dim=1, keepdim=True),
        "opacities": torch.rand((n,), generator=g),
        "confidence": 0.05 + torch.rand((n,), generator=g),
    }


def test_fuse_pairs_backends_match_a_float64_reference():
    g = torch.Generator().manual_seed(0)
    M, N, P = 3000, 2000, 1500
    glob0 = _random_geometry(M, g)
    loc = _random_geometry(N, g)
    local = LocalGaussians(**loc, depth=torch.rand(N), cell=torch.arange(N), instance=torch.full((N,), -1), grid=(40, 50))
    li = torch.randperm(N, generator=g)[:P]
    gi = torch.randperm(M, generator=g)[:P]
    out = {}
    for backend in ("numba", "torch"):
        store = GaussianStore({k: (tuple(v.shape[1:]), torch.float32) for k, v in glob0.items()}, "cpu")
        store.append(**{k: v.clone() for k, v in glob0.items()})
        fuse_pairs(store, local, li, gi, backend=backend)
        out[backend] = {k: store[k].clone() for k in _GEOMETRY}
    # float64 reference of eq. 2a / 2b
    wl, wg = loc["confidence"][li].double(), glob0["confidence"][gi].double()
    ref = {k: v.double().clone() for k, v in glob0.items()}
    for k in ("means", "colors", "scales", "opacities"):
        shape = (-1,) + (1,) * (loc[k].ndim - 1)
        ref[k][gi] = (wl.reshape(shape) * loc[k][li].double() + wg.reshape(shape) * ref[k][gi]) / (wl + wg).reshape(shape)
    ql, qg = loc["quats"][li].double(), ref["quats"][gi]
    ql = torch.where((ql * qg).sum(1, keepdim=True) < 0, -ql, ql)
    q = (wl[:, None] * ql + wg[:, None] * qg) / (wl + wg)[:, None]
    ref["quats"][gi] = q / q.norm(dim=1, keepdim=True)
    ref["confidence"][gi] = wl + wg
    for backend, got in out.items():
        for k in _GEOMETRY:
            torch.testing.assert_close(got[k].double(), ref[k], atol=2e-6, rtol=1e-5, msg=f"{backend} {k}")
        untouched = torch.ones(M, dtype=torch.bool)
        untouched[gi] = False
        assert torch.equal(got["means"][untouched], glob0["means"][untouched])


def _random_sparse(M: int, S: int, g: torch.Generator):
    """Sorted caches with dead tails; some rows empty."""
    w = torch.rand((M, S), generator=g).sort(1, descending=True).values
    live = torch.randint(0, S + 1, (M,), generator=g)
    w = torch.where(torch.arange(S)[None] < live[:, None], w, torch.zeros_like(w))
    idx = torch.where(w > 0, torch.randint(0, 500, (M, S), generator=g, dtype=torch.int32), torch.zeros((M, S), dtype=torch.int32))
    return idx, w


def test_sparse_cache_update_backends_agree_with_ties():
    g = torch.Generator().manual_seed(1)
    M, S, P = 4000, 5, 3000
    idx0, w0 = _random_sparse(M, S, g)
    gi = torch.randperm(M, generator=g)[:P]
    entry = torch.randint(-1, 500, (P,), generator=g)  # -1: no instance, the row stays as it is
    wl = 0.05 + torch.rand(P, generator=g)
    wg = 0.05 + torch.rand(P, generator=g)
    # exact ties: wg = wl and an existing weight = wl give scaled weight 0.5 wl = the new weight exactly
    tie = torch.arange(P) % 4 == 0
    wg[tie] = wl[tie]
    slot = torch.randint(0, S, (P,), generator=g)
    w0[gi[tie], slot[tie]] = wl[tie]
    w0 = w0.sort(1, descending=True).values  # keep rows sorted (ids shuffle within rows, harmless)
    idx0 = torch.where(w0 > 0, idx0.clamp_min(1), torch.zeros_like(idx0))
    cfg = MapConfig()
    res = {}
    for backend in ("numba", "torch"):
        f = SparseField(cfg, Codebook("cpu"), "cpu", backend=backend)
        f.caches.append(sem_idx=idx0.clone(), sem_w=w0.clone())
        f.fuse_pairs(gi, entry, wl, wg)
        res[backend] = (f.sem_idx.clone(), f.sem_w.clone())
    (ia, wa), (ib, wb) = res["numba"], res["torch"]
    assert torch.equal(ia, ib)  # same arithmetic in float32; ties inserted after equal weights in both
    torch.testing.assert_close(wa, wb, atol=0, rtol=1e-6)
    # the tie rule: at a tie the new entry goes after the existing equal weight
    rows = gi[tie & (entry >= 0)]
    new_w = 0.5 * wl[tie & (entry >= 0)]
    for r, nw, e in zip(rows[:50].tolist(), new_w[:50].tolist(), entry[tie & (entry >= 0)][:50].tolist(), strict=True):
        pos = [j for j in range(S) if ia[r, j] == e and wa[r, j] == nw]
        if pos:  # not dropped off the tail
            assert pos[0] > 0 and float(wa[r, pos[0] - 1]) >= nw
    # rows without evidence are unchanged
    none = gi[entry < 0]
    assert torch.equal(ia[none], idx0[none]) and torch.equal(wa[none], w0[none])


# ------------------------------------------------------------------------------------- streams
def match_by_position(a: torch.Tensor, b: torch.Tensor, tol: float):
    """Mutual nearest neighbours within ``tol`` between centres a [Na, 3] and b [Nb, 3] -> (ia, ib)."""
    ta, tb = cKDTree(a.double().numpy()), cKDTree(b.double().numpy())
    d_ab, j_ab = tb.query(a.double().numpy(), distance_upper_bound=tol)
    _, j_ba = ta.query(b.double().numpy(), distance_upper_bound=tol)
    ia = np.nonzero(np.isfinite(d_ab))[0]
    ib = j_ab[ia]
    mutual = j_ba[ib] == ia
    return torch.from_numpy(ia[mutual]), torch.from_numpy(ib[mutual])


def assert_maps_agree(fast: OnlineMapper, ref: OnlineMapper, max_unmatched: float = 0.005):
    a, b = fast.gaussians(), ref.gaussians()
    assert abs(len(a) - len(b)) <= max(2, len(b) // 500)
    ia, ib = match_by_position(a.means, b.means, 1e-4)
    unmatched = 1 - len(ia) / max(len(a), len(b))
    assert unmatched < max_unmatched, f"{unmatched:.4%} of the Gaussians have no partner"
    for name in ("colors", "scales", "opacities", "confidence"):
        torch.testing.assert_close(getattr(a, name)[ia], getattr(b, name)[ib], atol=1e-4, rtol=1e-4, msg=name)
    assert float((a.quats[ia] * b.quats[ib]).sum(1).abs().min()) > 1 - 1e-4
    torch.testing.assert_close(a.codebook, b.codebook)
    same = (a.sem_idx[ia] == b.sem_idx[ib]).all(1)
    assert float(same.float().mean()) > 0.99
    torch.testing.assert_close(a.sem_w[ia][same], b.sem_w[ib][same], atol=1e-5, rtol=1e-4)


def _run_pair(frames, config: MapConfig):
    fast, ref = OnlineMapper(config, backend="numba"), OnlineMapper(config, backend="torch")
    for f in frames:
        ra, rb = fast.add_frame(f), ref.add_frame(f)
        assert ra.keyframe == rb.keyframe
        assert abs(ra.num_fused - rb.num_fused) <= 2 + ra.num_fused // 1000
    return fast, ref


def synthetic_stream(n: int = 24, seed: int = 0):
    from embodiedsplat.synthetic import make_scene
    from embodiedsplat.synthetic.render import render_view
    from embodiedsplat.synthetic.trajectory import exploration_trajectory

    scene = make_scene(seed)
    poses = exploration_trajectory(scene.size, n, seed)
    g = torch.Generator().manual_seed(seed)
    for pose in poses:
        r = render_view(scene, pose, K, W, H)
        ids = r.box.numpy()
        rgb = (r.rgb.numpy() * 255).astype(np.uint8)
        feats = torch.randn(int(ids.max()) + 1, 8, generator=g)
        yield Frame(rgb, r.depth.numpy(), K, pose, instance_ids=ids, instance_features=feats, embedding_space="test")


def test_synthetic_stream_backends_build_the_same_map():
    frames = list(synthetic_stream())
    fast, ref = _run_pair(frames, MapConfig(keyframe_distance=0.05))
    assert fast.num_keyframes >= 10 and len(fast) > 20_000
    assert fast.stats()["codebook_size"] > 0
    assert_maps_agree(fast, ref)


def test_a_map_continues_with_another_backend():
    """The backend is a runtime choice: a map saved from one backend loads into the other."""
    frames = list(synthetic_stream(12, seed=1))
    a = OnlineMapper(MapConfig(), backend="numba")
    for f in frames[:6]:
        a.add_frame(f)
    b = OnlineMapper.from_state_dict(a.state_dict(), backend="torch")
    for f in frames[6:]:
        a.add_frame(f)
        b.add_frame(f)
    assert_maps_agree(a, b)


@pytest.mark.data
def test_kitchen_stream_backends_build_the_same_map(redkitchen_dir):
    from embodiedsplat.datasets import SevenScenesDataset

    ds = SevenScenesDataset(redkitchen_dir)

    def frames():
        for i in range(0, 120, 6):
            f = ds[i]
            g = torch.Generator().manual_seed(i)
            ids = (torch.arange(f.height)[:, None] // 80) * 8 + torch.arange(f.width)[None, :] // 80
            yield f.with_perception(ids, torch.randn(int(ids.max()) + 1, 16, generator=g), "synthetic")

    fast, ref = _run_pair(frames(), MapConfig())
    assert len(fast) > 100_000
    assert_maps_agree(fast, ref)


def test_pair_with_map_on_an_empty_map_pairs_nothing():
    f = random_frame(5)
    local = local_gaussians(f, MapConfig(), "cpu")
    li, gi = pair_with_map(torch.zeros((0, 3)), f.pose, f.intrinsics, local, MapConfig())
    assert li.numel() == gi.numel() == 0


def test_zbuffer_backends_agree_behind_the_camera_and_on_rounding_boundaries():
    # z = 0 and z < 0 (the numba projection divides by them before it drops them), and centres that
    # project half-way between two cells (all but 4.5 exactly in float32; both backends round half to even)
    g = torch.Generator().manual_seed(7)
    stride, grid = 2, (30, 40)
    Kb = Intrinsics(100.0, 100.0, 40.0, 30.0)
    z = torch.tensor([0.0, -1.0, -1e-7, 1e-7, 2.0, 2.0, 2.0, 2.0])
    x = torch.tensor([0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    # u = 100 x / z + 40; col = (u - 1) / 2: x = (2 c + 1 + 1 - 40) z / 100 puts col at c + 0.5
    for c in (3.5, 4.5, 10.5, -0.5, 39.5):
        x = torch.cat([x, torch.tensor([(2 * c + 1 - 40) * 2.0 / 100.0])])
        z = torch.cat([z, torch.tensor([2.0])])
    rand = torch.rand((3000, 3), generator=g) * torch.tensor([4.0, 3.0, 6.0]) - torch.tensor([2.0, 1.5, 3.0])
    means = torch.cat([torch.stack([x, torch.zeros_like(x), z], 1), rand], 0).contiguous()
    pose = torch.eye(4, dtype=torch.float64)
    za, oa = zbuffer(means, pose, Kb, grid, stride, backend="numba")
    zb, ob = zbuffer(means, pose, Kb, grid, stride, backend="torch")
    assert torch.equal(oa, ob) and torch.equal(za, zb)
    assert not torch.isin(torch.arange(4), oa).any()  # z <= 1e-6: never on the grid


def test_pairing_backends_give_the_same_pairs_and_numba_sorts_them_by_global_id():
    from embodiedsplat import _fusion_numba
    from embodiedsplat.fusion import broader_fusion_pairs

    g = torch.Generator().manual_seed(11)
    cfg, cells, M, N = MapConfig(), 8000, 3_000_000, 6000  # M > 2^20: both radix digits count
    owner = torch.where(torch.rand(cells, generator=g) < 0.2, -1, torch.randperm(M, generator=g)[:cells])  # unique, as a z-buffer's
    zmin = torch.where(owner >= 0, 0.5 + 3 * torch.rand(cells, generator=g), torch.full((cells,), float("inf")))
    cell = torch.randperm(cells, generator=g)[:N]  # one local per cell, as from a frame
    depth = (zmin[cell].nan_to_num(posinf=2.0) + 0.3 * torch.randn(N, generator=g)).clamp_min(0.1)
    li_t, gi_t = broader_fusion_pairs(depth, cell, zmin, owner, cfg)
    li_n, gi_n = _fusion_numba.broader_pairs_numba(depth, cell, zmin, owner, cfg, M)
    assert 0.2 * N < li_t.numel() < N  # some pair, some do not
    # the same pairs (a pair is a (local, global) tuple) ...
    key = lambda li, gi: sorted(zip(li.tolist(), gi.tolist(), strict=True))  # noqa: E731
    assert key(li_n, gi_n) == key(li_t, gi_t)
    # ... sorted by global id (each global id pairs at most once)
    assert bool((gi_n[1:] > gi_n[:-1]).all())


@pytest.mark.parametrize("case", ["random", "one-valid-last", "none-valid"])
def test_any_valid_depth_backends_agree(case):
    from embodiedsplat.gaussians import any_valid_depth

    g = torch.Generator().manual_seed(3)
    cfg = MapConfig()
    d = torch.rand((48, 64), generator=g) * 12.0
    d[torch.rand((48, 64), generator=g) < 0.2] = float("nan")
    d[torch.rand((48, 64), generator=g) < 0.1] = float("inf")
    if case != "random":
        d = torch.full((48, 64), float("nan"))
        d[::2] = cfg.depth_max  # the bounds are exclusive
        d[1::4] = cfg.depth_min
        d[3::4] = -float("inf")
        if case == "one-valid-last":
            d[-1, -1] = 0.5 * (cfg.depth_min + cfg.depth_max)
    want = case != "none-valid"
    assert any_valid_depth(d, cfg, "numba") is want
    assert any_valid_depth(d, cfg, "torch") is want


@pytest.mark.parametrize("case", ["random", "bounds"])
def test_count_valid_depth_backends_agree_with_a_python_count(case):
    from embodiedsplat.gaussians import count_valid_depth

    g = torch.Generator().manual_seed(4)
    cfg = MapConfig()
    d = torch.rand((48, 64), generator=g) * 12.0
    d[torch.rand((48, 64), generator=g) < 0.2] = float("nan")
    d[torch.rand((48, 64), generator=g) < 0.1] = float("inf")
    d[torch.rand((48, 64), generator=g) < 0.1] = -float("inf")
    if case == "bounds":  # the bounds are exclusive
        d[::3] = cfg.depth_max
        d[1::3] = cfg.depth_min
        d[5, 7] = 0.5 * (cfg.depth_min + cfg.depth_max)
    lo, hi = float(np.float32(cfg.depth_min)), float(np.float32(cfg.depth_max))  # the bounds as float32 depth meets them
    want = sum(1 for v in d.reshape(-1).tolist() if math.isfinite(v) and lo < v < hi)
    assert 0 < want < d.numel()
    assert count_valid_depth(d, cfg, "numba") == want
    assert count_valid_depth(d, cfg, "torch") == want


def test_depth_coverage_reports_the_valid_fraction_of_sensor_depth():
    cfg = MapConfig()
    d = torch.full((32, 40), 2.0)
    d[:8] = 0.0                      # a hole (outside the valid range)
    d[8:12, :10] = float("nan")      # 40 NaN pixels
    rgb = torch.zeros((32, 40, 3), dtype=torch.uint8)
    frame = Frame(rgb, d, Intrinsics(30.0, 30.0, 20.0, 16.0), torch.eye(4, dtype=torch.float64))
    rep = OnlineMapper(cfg).add_frame(frame)
    assert rep.keyframe
    assert rep.depth_coverage == pytest.approx((32 * 40 - 8 * 40 - 40) / (32 * 40), abs=1e-12)


def test_supplied_depth_confidence_still_masks_the_keyframe_depth():
    # the keyframe path keeps the frame as it is only when the source returns the frame's own depth;
    # a supplied confidence masks the depth (a new tensor), and that masked depth must be the one used
    d = torch.full((32, 40), 2.0)
    conf = torch.ones((32, 40))
    conf[:16] = 0.0                  # the top half untrusted: holes
    rgb = torch.zeros((32, 40, 3), dtype=torch.uint8)
    frame = Frame(rgb, d, Intrinsics(30.0, 30.0, 20.0, 16.0), torch.eye(4, dtype=torch.float64), depth_confidence=conf)
    rep = OnlineMapper(MapConfig(depth_source="supplied")).add_frame(frame)
    assert rep.depth_coverage == pytest.approx(0.5, abs=1e-12)
    full = OnlineMapper(MapConfig(depth_source="sensor")).add_frame(frame)  # the sensor ignores the confidence
    assert full.depth_coverage == 1.0
    assert 0 < rep.num_appended < full.num_appended


def _cull_inputs(seed: int):
    """Centres around and behind a camera, ~1/3 of them on or next to the edges of the grid's frustum
    (within float32 rounding of a cell's bounds), in blocks that are patches of the scene, plus rows
    with z ~ 0, NaN and inf coordinates."""
    from embodiedsplat._fusion_numba import CULL_BLOCK

    g = torch.Generator().manual_seed(seed)
    stride, grid = 2, (30, 40)
    Kc = Intrinsics(100.0, 95.0, 40.0, 29.5)
    h, w = grid
    blocks = []
    for b in range(60):  # each block: a small cloud somewhere in a 20 m cube around the camera
        c = (torch.rand(3, generator=g) - 0.5) * 20.0
        blocks.append(c + 0.3 * torch.randn((CULL_BLOCK, 3), generator=g))
    # blocks that are tiny clouds just inside / outside an edge of the grid's frustum (u or v a fraction
    # of a pixel from the first / last cells' outer bounds): a cull tighter than the projection skips some
    edges = []
    lo_u, hi_u = stride // 2 - 0.5 * stride, stride // 2 + (w - 0.5) * stride
    lo_v, hi_v = stride // 2 - 0.5 * stride, stride // 2 + (h - 0.5) * stride
    for k in range(16):
        z = 0.3 + 6.0 * float(torch.rand(1, generator=g))
        off = (0.03, 0.3, -0.03, -0.3)[k % 4]   # pixels inside (> 0) or outside (< 0) the grid
        side = (k // 4) % 4
        u = float(torch.rand(1, generator=g)) * w * stride
        v = float(torch.rand(1, generator=g)) * h * stride
        u = (lo_u + off, hi_u - off, u, u)[side]
        v = (v, v, lo_v + off, hi_v - off)[side]
        c = torch.tensor([(u - Kc.cx) / Kc.fx * z, (v - Kc.cy) / Kc.fy * z, z], dtype=torch.float64)
        edges.append(c + 1e-6 * z * torch.randn((CULL_BLOCK, 3), generator=g, dtype=torch.float64))
    cam = torch.cat(edges, 0)
    special = torch.tensor([[0.0, 0.0, 1e-7], [0.0, 0.0, -1e-7], [1e-3, 0.0, 1e-6], [0.0, 0.0, 0.0],
                            [float("nan"), 0.0, 1.0], [0.0, float("inf"), 1.0], [0.0, 0.0, float("inf")]])
    cam = torch.cat([cam, special.double()], 0)
    pose = torch.eye(4, dtype=torch.float64)
    a = 0.3  # a rotated, shifted camera: the cull's planes are not axis-aligned
    pose[:3, :3] = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]],
                                dtype=torch.float64)
    pose[:3, 3] = torch.tensor([0.5, -0.2, 0.3], dtype=torch.float64)
    edge = (cam @ pose[:3, :3].T + pose[:3, 3]).float()
    means = torch.cat(blocks[:30] + [edge] + blocks[30:], 0).contiguous()
    return means, pose, Kc, grid, stride


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_frustum_cull_gives_the_z_buffer_of_every_row_and_skips_blocks_out_of_view(seed):
    from embodiedsplat import _fusion_numba
    from embodiedsplat._fusion_numba import CULL_BLOCK
    from embodiedsplat.fusion import BlockBounds

    means, pose, Kc, grid, stride = _cull_inputs(seed)
    bounds = BlockBounds()
    za, oa = zbuffer(means, pose, Kc, grid, stride, backend="numba", bounds=bounds)
    zb, ob = zbuffer(means, pose, Kc, grid, stride, backend="numba")
    assert torch.equal(oa, ob) and torch.equal(za, zb)   # bit for bit
    assert int((oa >= 0).sum()) > 30
    # the edge blocks just inside own cells of the grid's first / last rows and columns
    assert bool(torch.isin(torch.arange(30 * CULL_BLOCK, 46 * CULL_BLOCK), oa).any())
    # and blocks out of view are skipped
    T = pose.to(torch.float32).numpy()
    R, t = np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])
    planes = _fusion_numba.frustum_planes(R, t, Kc, grid, stride)
    nb = -(-means.shape[0] // _fusion_numba.CULL_BLOCK)
    seen = [_fusion_numba._box_may_be_seen(bounds.boxes, b, planes, float(np.abs(t).max())) for b in range(nb)]
    assert 5 < sum(seen) < nb - 10
    # a seen block's box holds its rows (the cull's premise)
    for b in range(nb):
        rows = means[b * _fusion_numba.CULL_BLOCK : (b + 1) * _fusion_numba.CULL_BLOCK].double()
        ok = ~rows.isnan()
        box = torch.from_numpy(bounds.boxes[b]).double()
        assert bool(((rows >= box[:3]) | ~ok).all() and ((rows <= box[3:]) | ~ok).all())


def test_block_bounds_follow_writes_and_appends_of_the_map():
    """Moved rows (will_write, then an in-place write), appended rows and a reload: the culled z-buffer
    stays that of every row."""
    from embodiedsplat.fusion import BlockBounds

    means, pose, Kc, grid, stride = _cull_inputs(3)
    store = GaussianStore({"means": ((3,), torch.float32)}, "cpu")
    bounds = BlockBounds()
    store.watch(bounds)
    n0 = means.shape[0] // 2
    store.append(means=means[:n0])
    g = torch.Generator().manual_seed(4)

    def check():
        m = store["means"]
        za, oa = zbuffer(m, pose, Kc, grid, stride, backend="numba", bounds=bounds)
        zb, ob = zbuffer(m, pose, Kc, grid, stride, backend="numba")
        assert torch.equal(oa, ob) and torch.equal(za, zb)
        return int((oa >= 0).sum())

    check()
    for step in range(4):
        # move rows far (into view, out of view) as a fusion might, after saying so
        rows = torch.randperm(len(store), generator=g)[:2000]
        store.will_write(rows)
        store["means"][rows] = means[n0 + torch.randint(0, means.shape[0] - n0, (2000,), generator=g)]
        check()
        store.append(means=means[n0 + 500 * step : n0 + 500 * (step + 1)])
        check()
    state = store.state_dict()
    state["means"] = state["means"].flip(0).contiguous()
    store.load_state_dict(state)   # every row may differ: the bounds start over
    assert check() > 0


@pytest.mark.parametrize("grid", [(30, 40), (17, 23), (240, 320)])
def test_unpaired_morton_order_backends_agree_and_keep_every_unpaired_local(grid):
    from embodiedsplat.fusion import morton_codes, unpaired_in_morton_order

    g = torch.Generator().manual_seed(grid[0])
    h, w = grid
    cell = torch.sort(torch.randperm(h * w, generator=g)[: (h * w * 3) // 4]).values   # valid cells, ascending
    N = cell.numel()
    local = LocalGaussians(*(torch.zeros(N, 3),) * 4, *(torch.zeros(N),) * 3, cell, torch.full((N,), -1), grid)
    li = torch.randperm(N, generator=g)[: N // 3]
    a = unpaired_in_morton_order(local, li, backend="numba")
    b = unpaired_in_morton_order(local, li, backend="torch")
    assert torch.equal(a, b)
    expect = sorted(set(range(N)) - set(li.tolist()))
    assert sorted(a.tolist()) == expect
    codes = morton_codes(cell[a], w)
    assert bool((codes[1:] > codes[:-1]).all())
    # Morton order: the first 64 cells of a 16 x 16 grid are its top-left 8 x 8 quarter
    first = torch.sort(morton_codes(torch.arange(256), 16)).indices[:64]
    assert bool(((first // 16 < 8) & (first % 16 < 8)).all())


def test_store_append_rows_is_append_of_the_gathered_rows():
    g = torch.Generator().manual_seed(5)
    spec = {"a": ((3,), torch.float32), "b": ((), torch.float16)}
    one, two = GaussianStore(spec, "cpu"), GaussianStore(spec, "cpu")
    for n in (0, 5, 3000, 17):   # 3000: past the first capacity (growth while gathering)
        src = {"a": torch.randn((4000, 3), generator=g), "b": torch.randn(4000, generator=g)}  # b: float32 -> float16
        rows = torch.randperm(4000, generator=g)[:n]
        one.append(**{k: v.index_select(0, rows) for k, v in src.items()})
        two.append_rows(src, rows)
    assert len(one) == len(two) == 3022
    assert torch.equal(one["a"], two["a"]) and torch.equal(one["b"], two["b"])
    with pytest.raises(KeyError):
        two.append_rows({"a": src["a"]}, rows)
