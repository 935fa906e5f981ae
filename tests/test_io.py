"""3DGS PLY export (INRIA layout) and checksummed snapshots."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from embodiedsplat.errors import StateError
from embodiedsplat.io import SH_C0, load_snapshot, read_ply, save_snapshot, write_ply
from embodiedsplat.mapper import GaussianView


def _view(m=50, slots=5, k=7, d=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.nn.functional.normalize(torch.randn(m, 4, generator=g), dim=1)
    w = torch.rand(m, slots, generator=g)
    w[::3, 2:] = 0
    return GaussianView(
        means=torch.randn(m, 3, generator=g), scales=torch.rand(m, 3, generator=g) * 0.1 + 1e-3, quats=q,
        opacities=torch.rand(m, generator=g) * 0.98 + 0.01, colors=torch.rand(m, 3, generator=g),
        confidence=torch.rand(m, generator=g), sem_idx=torch.randint(0, k, (m, slots), generator=g, dtype=torch.int32),
        sem_w=w, codebook=torch.nn.functional.normalize(torch.randn(k, d, generator=g), dim=1),
    )


def test_ply_inria_layout_round_trip(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    v = _view()
    write_ply(tmp_path / "a.ply", v, codebook_path=tmp_path / "a.npy")
    data = plyfile.PlyData.read(str(tmp_path / "a.ply"))["vertex"].data
    names = data.dtype.names
    assert names[:17] == ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                          "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")
    assert len(data) == 50
    np.testing.assert_allclose(np.stack([data["x"], data["y"], data["z"]], 1), v.means.numpy())
    np.testing.assert_allclose(1 / (1 + np.exp(-data["opacity"].astype(np.float64))), v.opacities.numpy(), atol=1e-6)
    np.testing.assert_allclose(np.exp(np.stack([data[f"scale_{i}"] for i in range(3)], 1)), v.scales.numpy(),
                               rtol=1e-6)
    np.testing.assert_allclose(np.stack([data[f"rot_{i}"] for i in range(4)], 1), v.quats.numpy())  # w x y z
    np.testing.assert_allclose(np.stack([data[f"f_dc_{i}"] for i in range(3)], 1) * SH_C0 + 0.5, v.colors.numpy(),
                               atol=1e-6)
    live = v.sem_w.numpy() > 0
    idx = np.stack([data[f"sem_idx_{i}"] for i in range(5)], 1)
    np.testing.assert_array_equal(idx, np.where(live, v.sem_idx.numpy(), -1))
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), v.codebook.numpy())
    ours = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(ours["opacity"], data["opacity"])


def test_ply_without_semantics_and_empty(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    v = _view(m=0)
    write_ply(tmp_path / "e.ply", v, semantics=False)
    data = plyfile.PlyData.read(str(tmp_path / "e.ply"))["vertex"]
    assert data.count == 0 and len(data.data.dtype.names) == 17


def test_snapshot_round_trip_and_corruption(tmp_path):
    state = {"a": torch.arange(10), "nested": {"x": torch.rand(3, 2), "name": "s"}, "n": 3, "none": None}
    path = save_snapshot(tmp_path / "s.snap", state, {"session_id": "abc"})
    assert [p.name for p in tmp_path.iterdir()] == ["s.snap"]  # no temp file left behind
    back, meta = load_snapshot(path)
    assert meta == {"session_id": "abc"}
    assert torch.equal(back["a"], state["a"]) and torch.equal(back["nested"]["x"], state["nested"]["x"])
    assert back["n"] == 3 and back["none"] is None and back["nested"]["name"] == "s"
    raw = bytearray(path.read_bytes())
    raw[-5] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(StateError, match="checksum"):
        load_snapshot(path)
    (tmp_path / "bad.snap").write_bytes(b"garbage")
    with pytest.raises(StateError, match="magic"):
        load_snapshot(tmp_path / "bad.snap")


def test_snapshot_of_real_mapper_is_exact(tmp_path):
    from embodiedsplat import Frame, Intrinsics, MapConfig, OnlineMapper

    rng = np.random.default_rng(0)
    m = OnlineMapper(MapConfig())
    depth = (1.0 + 0.2 * rng.random((24, 32))).astype(np.float32)
    ids = np.zeros((24, 32), np.int64)
    ids[:, 16:] = 1
    f = Frame(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8), depth, Intrinsics(30, 30, 16, 12), np.eye(4),
              instance_ids=ids, instance_features=np.eye(4, dtype=np.float32)[:2], embedding_space="t")
    m.add_frame(f)
    save_snapshot(tmp_path / "m.snap", m.state_dict())
    state, _ = load_snapshot(tmp_path / "m.snap")
    m2 = OnlineMapper.from_state_dict(state)
    assert m2.stats() == m.stats()
    torch.testing.assert_close(m2.gaussians().means, m.gaussians().means, rtol=0, atol=0)
