"""OnlineMapper: fusion counts on known geometry, 7-Scenes growth, state round trip, atomic rejects."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from embodiedsplat import Frame, FrameError, Intrinsics, MapConfig, OnlineMapper, StateError
from embodiedsplat.errors import EmbeddingSpaceError

H, W = 48, 64
K = Intrinsics(100.0, 100.0, 31.5, 23.5)


def plane_frame(z=2.0, tx=0.0, ids=None, feats=None, space="test"):
    pose = np.eye(4)
    pose[0, 3] = tx
    depth = np.full((H, W), z, np.float32)
    rgb = np.full((H, W, 3), 128, np.uint8)
    return Frame(rgb, depth, K, pose, instance_ids=ids, instance_features=feats,
                 embedding_space=space if ids is not None else None)


def two_instances(D=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    ids = torch.zeros(H, W, dtype=torch.int64)
    ids[:, W // 2:] = 1
    ids[:4] = -1  # a strip without any instance
    return ids, torch.randn(2, D, generator=g)


def test_plane_seen_twice_is_fused_not_duplicated():
    m = OnlineMapper(MapConfig(warmup_frames=10))
    r1 = m.add_frame(plane_frame(2.0))
    n = (H // 2) * (W // 2)
    assert (r1.num_local, r1.num_fused, r1.num_appended) == (n, 0, n)
    r2 = m.add_frame(plane_frame(2.05))  # within delta = max(0.05 d, 0.1): same surface
    assert (r2.num_fused, r2.num_appended, r2.num_gaussians) == (n, 0, n)
    z = m.gaussians().means[:, 2]
    # equal confidences on a fronto-parallel plane at the same depth ratio: the fused z lies between
    assert float(z.min()) > 2.0 and float(z.max()) < 2.05
    c1 = 1.0 / (1 + (2.0 / 3.0) ** 2)
    c2 = 1.0 / (1 + (2.05 / 3.0) ** 2)
    # the centre pixel's ray is the optical axis (cos = 1 up to the half-pixel offset)
    expect = (c1 * 2.0 + c2 * 2.05) / (c1 + c2)
    assert abs(float(z.median()) - expect) < 2e-3
    r3 = m.add_frame(plane_frame(1.5))  # 0.5 m in front: a new surface, appended
    assert (r3.num_fused, r3.num_appended) == (0, n)


def test_sideways_motion_fuses_the_overlap_and_appends_the_rest():
    m = OnlineMapper(MapConfig())
    m.add_frame(plane_frame(2.0))
    # 32 px at z = 2 and f = 100 is 0.64 m: the second view sees 16 old grid columns and 16 new ones
    r = m.add_frame(plane_frame(2.0, tx=0.64))
    h, w = H // 2, W // 2
    assert r.keyframe
    assert (r.num_fused, r.num_appended, r.num_gaussians) == (h * 16, h * 16, h * w + h * 16)
    xs = m.gaussians().means[:, 0]
    assert float(xs.max()) > 0.64 + 0.3  # the new half extends the map to the right


def test_semantic_caches_follow_algorithm_1_through_the_mapper():
    ids, feats = two_instances()
    m = OnlineMapper(MapConfig(warmup_frames=10))
    m.add_frame(plane_frame(2.0, ids=ids, feats=feats))
    ids2, feats2 = two_instances(seed=1)
    m.add_frame(plane_frame(2.0, ids=ids2, feats=feats2))
    g = m.gaussians()
    assert g.codebook.shape == (4, 8)
    live = (g.sem_w > 0).sum(1)
    # rows 0-3 of the image have no instance: no semantic entry at all; the rest got one entry per view
    no_inst = live == 0
    assert int(no_inst.sum()) == 2 * (W // 2)
    assert set(live[~no_inst].tolist()) == {2}
    # scores: text equal to instance 1's second-view feature scores highest on the right half
    t = feats2[1] / feats2[1].norm()
    s = m.query(t)
    right = g.means[:, 0] > 0.2
    assert float(s[right & ~no_inst].mean()) > float(s[~right & ~no_inst].mean())
    labels, _ = m.classify(torch.stack([feats[0], feats[1]]))
    assert (labels[no_inst] == -1).all()
    assert float((labels[right & ~no_inst] == 1).float().mean()) > 0.99


def _state_equal(a: dict, b: dict) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_state_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_state_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda f: f.__class__(f.rgb, torch.zeros_like(f.depth), f.intrinsics, f.pose), "depth"),
        (lambda f: f.__class__(f.rgb, torch.full_like(f.depth, 50.0), f.intrinsics, f.pose), "depth"),
        (lambda f: f.with_perception(torch.zeros(H, W, dtype=torch.int64), torch.randn(1, 9), "test"), "instance_features"),
        (lambda f: f.with_perception(torch.zeros(H, W, dtype=torch.int64), torch.randn(1, 8), "other"), "embedding_space"),
    ],
)
def test_rejected_frames_leave_the_map_unchanged(make, field):
    ids, feats = two_instances()
    m = OnlineMapper(MapConfig())
    m.add_frame(plane_frame(2.0, ids=ids, feats=feats))
    before = m.state_dict()
    with pytest.raises(FrameError) as info:
        m.add_frame(make(plane_frame(2.0, tx=0.5)))
    assert info.value.field == field
    assert _state_equal(before, m.state_dict())


def test_query_errors_are_typed():
    m = OnlineMapper()
    m.add_frame(plane_frame())
    with pytest.raises(EmbeddingSpaceError, match="no semantic"):
        m.query(torch.randn(8))
    ids, feats = two_instances()
    m.add_frame(plane_frame(2.0, tx=0.5, ids=ids, feats=feats))
    with pytest.raises(EmbeddingSpaceError, match=r"\[Q, 8\]"):
        m.query(torch.randn(2, 5))


def test_dense_mode_baseline_agrees_with_sparse_on_one_view():
    ids, feats = two_instances()
    sparse, dense = OnlineMapper(MapConfig()), OnlineMapper(MapConfig(semantic_mode="dense"))
    for mp in (sparse, dense):
        mp.add_frame(plane_frame(2.0, ids=ids, feats=feats))
    t = torch.randn(3, 8)
    t = t / t.norm(dim=1, keepdim=True)
    torch.testing.assert_close(sparse.query(t), dense.query(t), atol=1e-5, rtol=0)
    assert dense.stats()["memory"]["dense_feature_bytes"] == len(dense) * 8 * 4


def synthetic_perception(frame: Frame, index: int, D: int = 16) -> Frame:
    """Instances = 80x80 blocks of the image, features random per frame (seeded by index)."""
    g = torch.Generator().manual_seed(index)
    ids = (torch.arange(frame.height)[:, None] // 80) * 8 + torch.arange(frame.width)[None, :] // 80
    return frame.with_perception(ids, torch.randn(int(ids.max()) + 1, D, generator=g), "synthetic")


@pytest.fixture(scope="module")
def kitchen_run(redkitchen_dir):
    from embodiedsplat.datasets import SevenScenesDataset

    ds = SevenScenesDataset(redkitchen_dir)
    m = OnlineMapper(MapConfig())
    reports = [m.add_frame(synthetic_perception(ds[i], i)) for i in range(100)]
    return ds, m, reports


def test_kitchen_stream_selects_keyframes_and_grows_sublinearly(kitchen_run):
    _, m, reports = kitchen_run
    keys = [r for r in reports if r.keyframe]
    assert 3 <= len(keys) < 60
    st = m.stats()
    assert st["keyframes"] == len(keys) and st["skipped"] == 100 - len(keys) and st["frames_received"] == 100
    total_local = sum(r.num_local for r in keys)
    fused = sum(r.num_fused for r in keys)
    assert len(m) == sum(r.num_appended for r in keys)
    assert len(m) < 0.6 * total_local and fused > 0.4 * (total_local - keys[0].num_local)
    assert st["codebook_size"] == 48 * len(keys)
    g = m.gaussians()
    assert torch.isfinite(g.means).all() and (g.opacities > 0).all()
    torch.testing.assert_close(g.quats.norm(dim=1), torch.ones(len(m)), atol=1e-5, rtol=0)
    assert st["memory"]["compression_ratio"] > 1


def test_kitchen_state_round_trip_is_exact(kitchen_run, tmp_path):
    ds, m, _ = kitchen_run
    path = tmp_path / "map.pt"
    torch.save(m.state_dict(), path)
    restored = OnlineMapper.from_state_dict(torch.load(path, weights_only=False))
    assert _state_equal(m.state_dict(), restored.state_dict())
    t = torch.randn(2, 16)
    assert torch.equal(m.query(t), restored.query(t))
    # both continue identically


    twin = OnlineMapper.from_state_dict(copy.deepcopy(m.state_dict()))
    f = synthetic_perception(ds[150], 150)
    ra, rb = twin.add_frame(f), restored.add_frame(f)
    assert (ra.num_fused, ra.num_appended) == (rb.num_fused, rb.num_appended)
    assert _state_equal({k: v for k, v in twin.state_dict().items() if k != "counters"},
                        {k: v for k, v in restored.state_dict().items() if k != "counters"})
    with pytest.raises(StateError, match="cache_length"):
        OnlineMapper(MapConfig(cache_length=4)).load_state_dict(m.state_dict())


def test_floater_removal_lowers_opacity_of_gaussians_in_front_of_surfaces():
    m = OnlineMapper(MapConfig(warmup_frames=10))
    m.add_frame(plane_frame(2.0))
    # a floater: a small patch observed once at 1.0 m in front of the wall ...
    depth = np.full((H, W), 2.0, np.float32)
    depth[18:30, 26:38] = 1.0
    n = len(m)
    r = m.add_frame(Frame(np.full((H, W, 3), 128, np.uint8), depth, K, np.eye(4)))
    assert r.num_appended == 36
    # ... and then the wall seen three more times without it. Broader fusion pairs the wall pixels behind the
    # patch with it (d_l - min d_g = +1 m < 15 m) and pulls it back, but it stays in front of the wall.
    for z in (2.0, 2.0, 2.0):
        m.add_frame(plane_frame(z))
    g = m.gaussians()
    floater = torch.zeros(len(m), dtype=torch.bool)
    floater[n:n + 36] = True
    floater &= g.means[:, 2] < 1.9  # edge cells have grazing normals, low confidence, and were pulled back
    assert int(floater.sum()) >= 16
    before = g.opacities.clone()
    lowered = m.remove_floaters()
    assert lowered >= int(floater.sum())
    assert (g.opacities[floater] < 0.5 * before[floater]).all()
    assert torch.equal(g.opacities[~floater], before[~floater])


def test_local_gaussians_are_disks_on_the_surface():
    """A tilted plane: every disk's thin axis is the plane normal, centres lie on the plane."""
    from embodiedsplat.gaussians import local_gaussians
    from embodiedsplat.geometry import matrix_from_quaternion

    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    # plane n . X = 2 with n = normalise(0.3, -0.2, -1) (facing the camera); depth along each pixel ray
    n = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1)
    depth = (-2.0 / (rays @ n)).astype(np.float32)
    pose = np.eye(4)
    pose[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # a camera rotated about z
    pose[:3, 3] = [1.0, 2.0, 3.0]
    f = Frame(np.zeros((H, W, 3), np.uint8), depth, K, pose)
    lg = local_gaussians(f, MapConfig(), torch.device("cpu"))
    R = torch.tensor(pose[:3, :3], dtype=torch.float32)
    n_world = R @ torch.tensor(n, dtype=torch.float32)
    thin = matrix_from_quaternion(lg.quats)[:, :, 2]  # the local z axis (smallest scale)
    interior = (lg.confidence > 0.5)
    assert float((thin[interior] @ n_world).abs().min()) > 0.999
    on_plane = (lg.means - torch.tensor(pose[:3, 3], dtype=torch.float32)) @ R @ torch.tensor(n, dtype=torch.float32)
    torch.testing.assert_close(on_plane, torch.full_like(on_plane, -2.0), atol=1e-4, rtol=0)
    assert (lg.scales[:, 2] < lg.scales[:, 0]).all()


# numba vs torch equivalence of every stage and of whole streams: tests/test_fusion.py


def test_state_saved_with_the_retired_cpu_kernels_setting_still_loads():
    """States of the version that had ``MapConfig.cpu_kernels`` carry it in their config dict; the
    backend is now a runtime choice, so the key is dropped and the map loads (with any backend)."""
    ids, feats = two_instances()
    m = OnlineMapper(MapConfig())
    m.add_frame(plane_frame(2.0, ids=ids, feats=feats))
    state = m.state_dict()
    assert "cpu_kernels" not in state["config"]
    old = copy.deepcopy(state)
    old["config"]["cpu_kernels"] = False
    for backend in ("auto", "torch", "numba"):
        restored = OnlineMapper.from_state_dict(copy.deepcopy(old), backend=backend)
        assert restored.backend == backend
        torch.testing.assert_close(restored.gaussians().sem_w, m.gaussians().sem_w, atol=0, rtol=0)
    twin = OnlineMapper(MapConfig())
    twin.load_state_dict(copy.deepcopy(old))
    assert len(twin) == len(m)
    assert MapConfig.from_dict({"cpu_kernels": True, "stride": 3}) == MapConfig(stride=3)


@pytest.mark.parametrize("mode", ["sparse", "dense"])
def test_states_written_by_the_cpu_kernels_version_load(mode):
    """tests/data/state_v1_cpu_kernels_*.pt were written by the code before this change
    (tests/data/make_state_v1_cpu_kernels.py, run on that version): they load exactly and continue."""
    from pathlib import Path

    state = torch.load(Path(__file__).parent / "data" / f"state_v1_cpu_kernels_{mode}.pt", weights_only=False)
    assert "cpu_kernels" in state["config"]
    for backend in ("numba", "torch"):
        m = OnlineMapper.from_state_dict(copy.deepcopy(state), backend=backend)
        g = m.gaussians()
        for name in ("means", "confidence", "sem_idx", "sem_w"):
            assert torch.equal(getattr(g, name), state["store"][name])
        assert torch.equal(g.codebook, state["codebook"]["features"])
        if mode == "dense":
            assert torch.equal(g.features, state["dense"]["features"])
        saved = m.state_dict()
        # the stereo references of the depth sources (issue 17) are the one key added since
        assert "cpu_kernels" not in saved["config"] and set(saved) == set(state) | {"depth_sources"}
        ids, feats = two_instances(D=4)
        r = m.add_frame(Frame(np.full((H, W, 3), 90, np.uint8), np.full((H, W), 1.52, np.float32), K,
                              np.eye(4), instance_ids=ids[:H, :W], instance_features=feats, embedding_space="t"))
        assert r.keyframe and r.num_fused > 0


def test_revision_changes_exactly_when_the_map_may_change():
    """Caches of derived data (the service's entry index) key on ``revision``: a keyframe and a
    state load bump it; a skipped frame and a rejected frame do not."""
    ids, feats = two_instances()
    m = OnlineMapper(MapConfig(warmup_frames=0))
    r0 = m.revision
    m.add_frame(plane_frame(2.0, ids=ids, feats=feats))
    r1 = m.revision
    assert r1 > r0
    assert m.add_frame(plane_frame(2.0, ids=ids, feats=feats)).skipped  # same pose: not a keyframe
    assert m.revision == r1
    bad = plane_frame(2.0, tx=0.5)
    with pytest.raises(FrameError):
        m.add_frame(bad.__class__(bad.rgb, torch.zeros_like(bad.depth), bad.intrinsics, bad.pose))
    assert m.revision == r1
    state = m.state_dict()
    m.load_state_dict(state)
    assert m.revision > r1


def test_classify_rule_defaults_to_feature_softmax_and_entry_softmax_stays_selectable():
    """The default changed (issue 14): the mapper classifies with the softmax of the fused eq. 8 score;
    the official code's per-entry softmax is one setting away. Three views with random features, so
    every Gaussian mixes several entries and the two rules give different probabilities."""
    from embodiedsplat import semantics

    assert MapConfig().classify_rule == "feature-softmax"
    g = torch.Generator().manual_seed(3)
    classes = torch.randn(5, 8, generator=g)
    out = {}
    for rule in ("feature-softmax", "entry-softmax"):
        m = OnlineMapper(MapConfig(warmup_frames=10, classify_rule=rule))
        for seed in range(3):
            ids, feats = two_instances(seed=seed)
            m.add_frame(plane_frame(2.0, ids=ids, feats=feats))
        v = m.gaussians()
        probs = m.classify(classes, return_probs=True, temperature=5.0)
        ref = semantics.classify(v.sem_idx, v.sem_w, v.codebook, classes, 5.0, return_probs=True, rule=rule)
        assert torch.allclose(probs, ref, atol=1e-6)
        out[rule] = probs
    live = (v.sem_w > 0).any(1)
    assert (out["feature-softmax"] - out["entry-softmax"])[live].abs().max() > 1e-3
