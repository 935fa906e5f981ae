"""The mapper's second thread (``OnlineMapper(threads=2)``): the z-buffer beside the local Gaussians,
half of the fusion and the keyframe's floater view / stereo references beside the other half. The map
must be the same bit for bit, row for row, as on one thread, and a deferred copy (copy-on-write) and a
write tracker must see every row the two halves write."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from embodiedsplat import Frame, Intrinsics, MapConfig, OnlineMapper
from embodiedsplat import mapper as mapper_module
from embodiedsplat.errors import ConfigError
from embodiedsplat.fusion import codebook_entries
from embodiedsplat.gaussians import copy_deferred, grid_shape, local_gaussians

K = Intrinsics(60.0, 60.0, 39.5, 29.5)
H, W = 60, 80


def frame(i: int, rng: np.random.Generator) -> Frame:
    """A noisy box room seen from a camera that moves and turns: later frames revisit (fuse in place) and
    see new surface (append); instance blocks with fresh features, some pixels without an instance."""
    a = 0.15 * i
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    pose[0, 3] = 0.1 * (i % 4)
    depth = (2.0 + 0.3 * np.sin(np.arange(W) / 9.0)[None] + 0.02 * rng.standard_normal((H, W))).astype(np.float32)
    depth[rng.random((H, W)) < 0.05] = 0.0          # holes
    inst = (np.arange(H)[:, None] // 20) * 4 + np.arange(W)[None] // 20
    inst[:, :8] = -1
    feats = rng.standard_normal((int(inst.max()) + 1, 16)).astype(np.float32)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    return Frame(rgb, depth, K, pose, instance_ids=inst, instance_features=torch.from_numpy(feats),
                 embedding_space="t")


def build(threads: int, frames: int = 10, config: MapConfig | None = None, snapshot_at: int | None = None):
    rng = np.random.default_rng(3)
    m = OnlineMapper(config or MapConfig(keyframe_distance=1e-6, warmup_frames=0, stride=1), threads=threads)
    reports, snap = [], None
    for i in range(frames):
        if i == snapshot_at:
            snap = (m.state_dict(), m.state_dict(copy=False), m.store.track_writes(), len(m))
        reports.append(m.add_frame(frame(i, rng)))
    return m, reports, snap


@pytest.fixture
def thread_everything(monkeypatch):
    """The second thread from the first row and pair (the defaults start at maps of 16,384 rows)."""
    monkeypatch.setattr(mapper_module, "_BESIDE_MIN_ROWS", 1)
    monkeypatch.setattr(mapper_module, "_SPLIT_MIN_PAIRS", 2)


def _same_state(a: dict, b: dict, path: str = "") -> None:
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b), path
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            if k != "totals_ms":
                _same_state(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same_state(x, y, f"{path}[{i}]")
    else:
        assert a == b, path


@pytest.mark.parametrize("weights", ["float32", "uint8"])
def test_two_threads_give_the_map_of_one_row_for_row(thread_everything, weights):
    cfg = MapConfig(keyframe_distance=1e-6, warmup_frames=0, stride=1, semantic_weight_dtype=weights)
    one, r1, _ = build(1, config=cfg)
    two, r2, _ = build(2, config=cfg)
    assert sum(r.num_fused for r in r2) > 1000 and sum(r.num_appended for r in r2[1:]) > 0   # both paths ran
    assert [r.num_fused for r in r1] == [r.num_fused for r in r2]
    _same_state(one.state_dict(), two.state_dict())
    assert len(one.views) == len(two.views) == 10
    for a, b in zip(one.views, two.views):
        assert torch.equal(a.depth, b.depth) and torch.equal(a.pose, b.pose)
    mvs_one, mvs_two = one.depth_sources["mvs"].views, two.depth_sources["mvs"].views
    assert len(mvs_one) == len(mvs_two) == 10
    assert all(torch.equal(a.gray, b.gray) for a, b in zip(mvs_one, mvs_two))


def test_two_threads_keep_copy_on_write_and_write_tracking_whole(thread_everything):
    m, _, (expected, deferred, tracker, n) = build(2, snapshot_at=5)
    before = expected["store"]
    changed = torch.zeros(n, dtype=torch.bool)
    for name in ("means", "confidence", "sem_w"):
        changed |= (m.store[name][:n] != before[name]).reshape(n, -1).any(1) if name in m.store.fields else \
            (m.sparse.sem_w[:n] != before[name]).any(1)
    assert int(changed.sum()) > 100                      # rows of both halves were written in place
    rows = tracker.take()
    assert rows is not None and bool(torch.isin(torch.nonzero(changed).squeeze(1), rows).all())
    _same_state(copy_deferred(deferred), expected)       # the rows' values at the call, every one saved


def test_the_default_thresholds_keep_small_maps_on_one_thread():
    m, reports, _ = build(None, frames=3)
    assert m.threads is None and len(m) < mapper_module._BESIDE_MIN_ROWS
    one, _, _ = build(1, frames=3)
    _same_state(one.state_dict(), m.state_dict())


def test_auto_threads_use_the_second_thread_only_while_a_core_is_idle(monkeypatch):
    m = OnlineMapper(MapConfig(), threads=None)
    monkeypatch.setattr(m, "_cpus", 2)
    monkeypatch.setattr(mapper_module.os, "getloadavg", lambda: (1.2, 1.0, 1.0))
    assert m._two_threads()
    monkeypatch.setattr(mapper_module.os, "getloadavg", lambda: (2.5, 1.0, 1.0))
    assert not m._two_threads()
    assert OnlineMapper(MapConfig(), threads=2)._two_threads()   # explicit: whatever the load
    assert not OnlineMapper(MapConfig(), threads=1)._two_threads()
    monkeypatch.setattr(m, "_cpus", 1)
    monkeypatch.setattr(mapper_module.os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    assert not m._two_threads()


@pytest.mark.parametrize("bad", [0, 3, True, 1.5])
def test_threads_must_be_one_or_two(bad):
    with pytest.raises(ConfigError, match="threads"):
        OnlineMapper(MapConfig(), threads=bad)


def test_codebook_entries_backends_agree():
    rng = np.random.default_rng(0)
    inst = torch.from_numpy(rng.integers(-1, 7, 5000))
    ids = torch.arange(100, 107) * 3                      # any ids, not only a range
    want = torch.where(inst >= 0, ids[inst.clamp_min(0)], torch.tensor(-1))
    assert torch.equal(codebook_entries(inst, ids, "numba"), want)
    assert torch.equal(codebook_entries(inst, ids, "torch"), want)


@pytest.mark.parametrize("stride", [1, 2, 3, 4])
def test_grid_shape_is_the_local_gaussians_grid(stride):
    f = frame(0, np.random.default_rng(1))
    for backend in ("numba", "torch"):
        assert local_gaussians(f, MapConfig(stride=stride), backend=backend).grid == grid_shape(H, W, stride)
    assert grid_shape(61, 81, stride) == ((61 - stride // 2 + stride - 1) // stride, (81 - stride // 2 + stride - 1) // stride)


def test_the_pose_quaternion_of_the_local_kernel_is_the_torch_one_bit_for_bit():
    from embodiedsplat._gaussians_numba import pose_quaternion
    from embodiedsplat.geometry import quaternion_from_matrix
    g = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(4000, 3, 3, dtype=torch.float64, generator=g))
    R = (q * torch.sign(torch.linalg.det(q))[:, None, None]).float()
    R[:8] = torch.eye(3)                                   # and the ties of the identity, half turns
    R[8:12] = torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    want = quaternion_from_matrix(R)
    got = torch.from_numpy(np.stack([pose_quaternion(r.numpy()) for r in R]))
    assert torch.equal(got, want)


def test_the_one_pass_fusion_of_geometry_and_caches_is_the_two_steps_bit_for_bit():
    from embodiedsplat import _fields_numba
    from embodiedsplat.fusion import fuse_pairs, fuse_pairs_and_caches
    from embodiedsplat.gaussians import LocalGaussians
    rng = np.random.default_rng(5)
    M, N, S, P = 3000, 2000, 5, 1500

    def rand(n, *shape):
        return torch.from_numpy(rng.random((n, *shape)).astype(np.float32))

    def unit(n):
        q = torch.from_numpy(rng.standard_normal((n, 4)).astype(np.float32))
        return (q / q.norm(dim=1, keepdim=True)).contiguous()

    glob = {"means": rand(M, 3), "colors": rand(M, 3), "scales": rand(M, 3), "quats": unit(M),
            "opacities": rand(M), "confidence": rand(M) + 0.05}
    local = LocalGaussians(rand(N, 3), rand(N, 3), rand(N, 3), unit(N), rand(N), rand(N) + 0.05, rand(N),
                           torch.arange(N), torch.zeros(N, dtype=torch.int64), (40, 50))
    w = torch.from_numpy(np.sort(rng.random((M, S)).astype(np.float32), 1)[:, ::-1].copy())
    w[rng.random((M, S)) < 0.3] = 0.0                                   # free slots
    w = torch.sort(w, 1, descending=True).values.contiguous()
    idx = torch.from_numpy(rng.integers(0, 50, (M, S)).astype(np.int32))
    li = torch.from_numpy(rng.permutation(N)[:P]).long()
    gi = torch.from_numpy(np.sort(rng.permutation(M)[:P])).long()
    entry = torch.from_numpy(rng.integers(-1, 60, N))                   # some locals without an entry
    a = {k: v.clone() for k, v in glob.items()}
    ia, wa = idx.clone(), w.clone()
    _fields_numba.update_caches_numba(ia, wa, gi, entry[li], local.confidence[li], a["confidence"][gi])
    fuse_pairs(a, local, li, gi, "numba")
    b = {k: v.clone() for k, v in glob.items()}
    ib, wb = idx.clone(), w.clone()
    assert fuse_pairs_and_caches(b, local, li, gi, entry, ib, wb, "numba")
    for k in glob:
        assert torch.equal(a[k], b[k]), k
    assert torch.equal(ia, ib) and torch.equal(wa, wb)
    assert not torch.equal(wa, w) and not torch.equal(a["means"], glob["means"])
    assert not fuse_pairs_and_caches(b, local, li, gi, entry, ib, wb.half(), "numba")   # float16 caches: not here
