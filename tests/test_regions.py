"""Superpoints (embodiedsplat.regions) and label smoothing over them (OnlineMapper smooth=...)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from embodiedsplat import ConfigError, MapConfig
from embodiedsplat.geometry import quaternion_z_to
from embodiedsplat.regions import connected_components, gaussian_normals, smooth_over_regions, superpoints


def _components_reference(n: int, edges: list[tuple[int, int]]) -> list[int]:
    parent = list(range(n))

    def root(x):
        while parent[x] != x:
            x = parent[x]
        return x

    for a, b in edges:
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    return [min(i for i in range(n) if root(i) == root(x)) for x in range(n)]


@pytest.mark.parametrize("seed", range(5))
def test_connected_components_match_union_find(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 300))
    E = int(rng.integers(0, 2 * n))
    a, b = rng.integers(0, n, E), rng.integers(0, n, E)
    # long chains too: pointer jumping must follow a path of n nodes
    if seed == 0:
        perm = rng.permutation(n)
        a, b = perm[:-1], perm[1:]
    got = connected_components(n, torch.as_tensor(a, dtype=torch.int64), torch.as_tensor(b, dtype=torch.int64))
    assert got.tolist() == _components_reference(n, list(zip(a.tolist(), b.tolist())))


def test_gaussian_normals_are_the_thinnest_axis():
    g = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(64, 3, generator=g, dtype=torch.float64), dim=1)
    q = quaternion_z_to(axis)  # local z -> axis; make z the thinnest
    scales = torch.tensor([[0.02, 0.03, 0.001]]).expand(64, 3)
    n = gaussian_normals(scales, q.float())
    assert torch.allclose((n.double() * axis).sum(1).abs(), torch.ones(64, dtype=torch.float64), atol=1e-5)


def _plane(g, n, origin, u, v, normal):
    """n points on the parallelogram origin + s u + t v, with 2 mm noise, and its normal."""
    st = torch.rand(n, 2, generator=g, dtype=torch.float64)
    p = torch.tensor(origin) + st[:, :1] * torch.tensor(u) + st[:, 1:] * torch.tensor(v)
    p = p + 0.002 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    return p.float(), torch.tensor(normal, dtype=torch.float32).expand(n, 3)


def _parts_scene():
    """Floor; a box on it (top 0.4 m up, a side face: a 90-degree crease each); a cabinet front with a
    drawer front 3 cm proud of it (a step); a floor patch of another colour. One grey unless said."""
    g = torch.Generator().manual_seed(1)
    parts = [
        _plane(g, 30000, (0.0, 0.0, 0.0), (2.0, 0, 0), (0, 2.0, 0), (0, 0, 1)),  # floor
        _plane(g, 3000, (0.52, 0.53, 0.4), (0.5, 0, 0), (0, 0.5, 0), (0, 0, -1)),  # box top (sign flipped)
        _plane(g, 3000, (0.52, 0.53, 0.0), (0, 0.5, 0), (0, 0, 0.4), (1, 0, 0)),  # box side
        _plane(g, 6000, (2.2, 0.0, 0.0), (0, 1.0, 0), (0, 0, 0.8), (1, 0, 0)),  # cabinet front
        _plane(g, 1500, (2.23, 0.3, 0.3), (0, 0.4, 0), (0, 0, 0.3), (-1, 0, 0)),  # drawer, 3 cm proud
        _plane(g, 6000, (0.0, 2.2, 0.0), (1.0, 0, 0), (0, 1.0, 0), (0, 0, 1)),  # floor, beyond a gap
    ]
    colours = [(0.5, 0.5, 0.5)] * 5 + [(0.5, 0.5, 0.5)]
    means = torch.cat([p for p, _ in parts])
    normals = torch.cat([n for _, n in parts])
    colors = torch.cat([torch.tensor(c).expand(len(p), 3) for (p, _), c in zip(parts, colours)])
    part = torch.cat([torch.full((len(p),), i) for i, (p, _) in enumerate(parts)])
    return means, normals, colors, part


def _shared(regions, part, i, j) -> set:
    return set(regions[part == i].tolist()) & set(regions[part == j].tolist())


def test_superpoints_never_cross_a_crease_a_step_or_a_gap():
    means, normals, colors, part = _parts_scene()
    r = superpoints(means, normals, colors)
    for i in range(6):
        for j in range(i + 1, 6):
            # the drawer lies inside the cabinet front's voxels' tangent plane by 3 cm: still cut
            assert not _shared(r, part, i, j), (i, j)
    # ... and each flat part is mostly one region (the crease voxels stay apart, unsmoothed)
    for i in (0, 1, 3, 5):
        counts = torch.bincount(r[part == i])
        assert counts.max() >= 0.8 * counts.sum(), (i, counts.max(), counts.sum())


def test_superpoints_cut_at_a_colour_boundary():
    means, normals, colors, part = _parts_scene()
    floor = part == 0
    red = floor & (means[:, 0] < 1.0)
    colors = colors.clone()
    colors[red] = torch.tensor([0.8, 0.2, 0.2])
    r = superpoints(means, normals, colors)
    assert not set(r[red].tolist()) & set(r[floor & ~red].tolist())
    # the region ids are dense 0..R-1 and deterministic under a permutation of the Gaussians
    assert int(r.max()) + 1 == r.unique().numel()
    perm = torch.randperm(len(means), generator=torch.Generator().manual_seed(0))
    rp = superpoints(means[perm], normals[perm], colors[perm])
    same = r[perm][:, None] == r[perm][None, :2000]
    assert torch.equal(same[:2000], (rp[:, None] == rp[None, :2000])[:2000])


def test_superpoints_check_their_inputs():
    with pytest.raises(ValueError):
        superpoints(torch.zeros(4, 3), torch.zeros(4, 2), torch.zeros(4, 3))
    with pytest.raises(ValueError):
        superpoints(torch.zeros(4, 3), torch.zeros(4, 3), torch.zeros(4, 3), voxel=0)
    assert superpoints(torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0, 3)).shape == (0,)
    with pytest.raises(ConfigError):
        MapConfig(smoothing="median")
    with pytest.raises(ConfigError):
        MapConfig(region_voxel=0.0)


def test_smooth_over_regions_is_the_weighted_region_mean():
    g = torch.Generator().manual_seed(2)
    M, C = 500, 4
    values = torch.rand(M, C, generator=g)
    regions = torch.randint(0, 40, (M,), generator=g)
    w = torch.rand(M, generator=g)
    w[regions == 7] = 0  # a region without weight keeps its rows
    out = smooth_over_regions(values, regions, w)
    for r in regions.unique().tolist():
        sel = regions == r
        if r == 7:
            assert torch.equal(out[sel], values[sel])
            continue
        ref = (values[sel].double() * w[sel, None].double()).sum(0) / w[sel].double().sum()
        assert torch.allclose(out[sel].double(), ref.expand(int(sel.sum()), C), atol=1e-6)
    one = smooth_over_regions(values[:, 0], regions, w)
    assert torch.allclose(one, out[:, 0])


@pytest.fixture(scope="module")
def speckled_map(tmp_path_factory):
    """A synthetic scene mapped from per-pixel-noisy class masks: 40% of the pixels of every view carry
    a random other class present in that view (one-hot class features, so classify reads the masks)."""
    from embodiedsplat import OnlineMapper
    from embodiedsplat.datasets import ScanNetDataset, read_labelled_ply
    from embodiedsplat.synthetic import SceneSpec, generate_scene

    sc = generate_scene(tmp_path_factory.mktemp("speckle"), SceneSpec(seed=5, n_frames=8, width=160, height=120, fx=144, fy=144))
    ds = ScanNetDataset(sc.root)
    rng = np.random.default_rng(0)
    maps = {}
    frames = []
    for i, f in enumerate(ds):
        sem = ds.labels(i)[0]
        present = np.unique(sem[sem > 0])
        ids = np.searchsorted(present, sem).astype(np.int64)
        flip = (rng.random(sem.shape) < 0.4) & (sem > 0)
        ids[flip] = rng.integers(0, len(present), int(flip.sum()))
        ids[sem == 0] = -1
        frames.append(f.with_perception(torch.as_tensor(ids), torch.eye(41)[torch.as_tensor(present)], "onehot"))
    for smoothing in ("none", "superpoints"):
        m = OnlineMapper(MapConfig(smoothing=smoothing))
        for f in frames:
            m.add_frame(f)
        maps[smoothing] = m
    return maps, read_labelled_ply(sc.gt_path)


def test_superpoint_smoothing_raises_miou_and_removes_speckle(speckled_map):
    from scipy.spatial import cKDTree

    from embodiedsplat.evaluation import evaluate_map

    maps, gt = speckled_map
    classes = sorted(set(gt.labels.tolist()) - {0})
    emb = torch.eye(41)[classes]
    miou = {k: evaluate_map(m, gt, classes, [str(c) for c in classes], None, class_embeddings=emb).scores.miou
            for k, m in maps.items()}
    assert miou["superpoints"] > miou["none"] + 0.05, miou  # measured 51.7 -> 70.9
    # speckle: among Gaussian pairs within 2 cm whose nearest GT points share a class, how often
    # do the predicted labels differ? (the same map, classified both ways)
    m = maps["none"]
    g = m.gaussians()
    xyz = g.means.numpy()
    truth = gt.labels[cKDTree(gt.points).query(xyz)[1]]
    pairs = cKDTree(xyz).query_pairs(0.02, output_type="ndarray")
    pairs = pairs[truth[pairs[:, 0]] == truth[pairs[:, 1]]]
    changes = {}
    for smooth in (False, True):
        labels = m.classify(emb, smooth=smooth)[0].numpy()
        changes[smooth] = float((labels[pairs[:, 0]] != labels[pairs[:, 1]]).mean())
    assert changes[True] < 0.5 * changes[False], changes  # measured 0.53 -> 0.16
    # the smoothed map of the same config agrees with smooth=True on the unsmoothed one
    assert torch.equal(maps["superpoints"].classify(emb)[0], m.classify(emb, smooth=True)[0])
    # query scores are smoothed the same way; Gaussians without semantics stay unlabelled
    live = (g.sem_w > 0).any(1)
    assert torch.equal(m.classify(emb, smooth=True)[0] < 0, ~live)
    s0, s1 = m.query(emb[:2]), m.query(emb[:2], smooth=True)
    assert s1.shape == s0.shape and not torch.equal(s0, s1)
