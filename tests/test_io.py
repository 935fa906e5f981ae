"""3DGS PLY export (INRIA layout), .splat records and checksummed snapshots."""

from __future__ import annotations

import io
import threading

import numpy as np
import pytest
import torch

from embodiedsplat.errors import FieldError, StateError
from embodiedsplat.io import SH_C0, load_snapshot, read_ply, read_splat, save_snapshot, write_ply, write_splat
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


INRIA = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
         "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def _check_base_fields(data, v):
    """plyfile vertex data against the view, in float64."""
    np.testing.assert_array_equal(np.stack([data["x"], data["y"], data["z"]], 1), v.means.numpy())
    assert np.all(np.stack([data[n] for n in ("nx", "ny", "nz")]) == 0)
    np.testing.assert_allclose(1 / (1 + np.exp(-data["opacity"].astype(np.float64))), v.opacities.numpy(), atol=1e-6)
    np.testing.assert_allclose(np.exp(np.stack([data[f"scale_{i}"] for i in range(3)], 1).astype(np.float64)),
                               v.scales.numpy(), rtol=1e-6)
    np.testing.assert_array_equal(np.stack([data[f"rot_{i}"] for i in range(4)], 1), v.quats.numpy())  # w x y z
    np.testing.assert_allclose(np.stack([data[f"f_dc_{i}"] for i in range(3)], 1) * SH_C0 + 0.5, v.colors.numpy(),
                               atol=1e-6)


def _check_gsply(path, v, sh_degree=0):
    """An independent 3DGS reader (gsply) gets the same Gaussians: no NaN, right stride, right activations."""
    gsply = pytest.importorskip("gsply")
    d = gsply.plyread(str(path))
    assert d.means.shape == (len(v), 3) and d.shN.shape == (len(v), (sh_degree + 1) ** 2 - 1, 3)
    np.testing.assert_array_equal(d.means, v.means.numpy())
    np.testing.assert_allclose(np.exp(d.scales.astype(np.float64)), v.scales.numpy(), rtol=1e-6)
    np.testing.assert_allclose(1 / (1 + np.exp(-d.opacities.astype(np.float64))), v.opacities.numpy(), atol=1e-6)
    np.testing.assert_array_equal(d.quats, v.quats.numpy())
    np.testing.assert_allclose(d.sh0 * SH_C0 + 0.5, v.colors.numpy(), atol=1e-6)
    assert not np.any(d.shN)


def test_ply_default_is_plain_inria_float32(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    v = _view(m=300, seed=1)
    write_ply(tmp_path / "a.ply", v)
    el = plyfile.PlyData.read(str(tmp_path / "a.ply"))["vertex"]
    assert [p.name for p in el.properties] == INRIA and {p.val_dtype for p in el.properties} == {"f4"}
    assert el.count == 300
    _check_base_fields(el.data, v)
    _check_gsply(tmp_path / "a.ply", v)
    assert [p.name for p in tmp_path.iterdir()] == ["a.ply"]  # no temporary file left behind


def test_ply_with_semantics_round_trip(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    v = _view()
    write_ply(tmp_path / "a.ply", v, semantics=True, codebook_path=tmp_path / "a.npy")
    el = plyfile.PlyData.read(str(tmp_path / "a.ply"))["vertex"]
    names = [p.name for p in el.properties]
    assert names == INRIA + ["confidence"] + [f"sem_idx_{i}" for i in range(5)] + [f"sem_w_{i}" for i in range(5)]
    assert {p.val_dtype for p in el.properties} == {"f4"}  # readers that assume float32 keep the stride
    data = el.data
    _check_base_fields(data, v)
    live = v.sem_w.numpy() > 0
    assert not live.all() and live.any()
    idx = np.stack([data[f"sem_idx_{i}"] for i in range(5)], 1)
    np.testing.assert_array_equal(idx, np.where(live, v.sem_idx.numpy(), -1))
    np.testing.assert_array_equal(np.stack([data[f"sem_w_{i}"] for i in range(5)], 1), v.sem_w.numpy())
    np.testing.assert_array_equal(data["confidence"], v.confidence.numpy())
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), v.codebook.numpy())
    _check_gsply(tmp_path / "a.ply", v)  # gsply 0.4.6 read NaN when sem_idx was an int property
    ours = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(ours["opacity"], data["opacity"])
    np.testing.assert_array_equal(ours["sem_idx_4"], data["sem_idx_4"])


def test_ply_sh_degree_pads_zero_rest_coefficients(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    v = _view(m=40, seed=2)
    write_ply(tmp_path / "d3.ply", v, sh_degree=3)
    el = plyfile.PlyData.read(str(tmp_path / "d3.ply"))["vertex"]
    names = [p.name for p in el.properties]
    assert names == INRIA[:9] + [f"f_rest_{i}" for i in range(45)] + INRIA[9:]  # the INRIA trainer's order
    _check_base_fields(el.data, v)
    _check_gsply(tmp_path / "d3.ply", v, sh_degree=3)
    for bad in (4, -1, 1.0, True):
        with pytest.raises(FieldError, match="sh_degree"):
            write_ply(tmp_path / "bad.ply", v, sh_degree=bad)


def test_ply_of_empty_map_is_valid(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    v = _view(m=0)
    for semantics in (False, True):
        write_ply(tmp_path / "e.ply", v, semantics=semantics)
        data = plyfile.PlyData.read(str(tmp_path / "e.ply"))["vertex"]
        assert data.count == 0 and len(data.data.dtype.names) == (17 + 11 if semantics else 17)
        assert len(read_ply(tmp_path / "e.ply")) == 0
    _check_gsply(tmp_path / "e.ply", v)


def test_ply_to_file_object_equals_file(tmp_path):
    v = _view(m=20, seed=3)
    buf = io.BytesIO()
    write_ply(buf, v, semantics=True)
    write_ply(tmp_path / "f.ply", v, semantics=True)
    assert buf.getvalue() == (tmp_path / "f.ply").read_bytes()


def _decode_splat(raw: bytes):
    """Decode .splat bytes from the published layout (byte offsets), independent of the writer's dtype."""
    assert len(raw) % 32 == 0
    rec = np.frombuffer(raw, np.uint8).reshape(-1, 32)
    pos = rec[:, 0:12].copy().view("<f4").reshape(-1, 3)
    scale = rec[:, 12:24].copy().view("<f4").reshape(-1, 3)
    rgba = rec[:, 24:28].astype(np.float64) / 255
    quat = (rec[:, 28:32].astype(np.float64) - 128) / 128
    return pos, scale, rgba, quat


def test_splat_records_match_map_within_quantisation(tmp_path):
    v = _view(m=500, seed=4)
    v.quats[:7] *= 3.0  # unnormalised quaternions are normalised on write
    write_splat(tmp_path / "a.splat", v)
    raw = (tmp_path / "a.splat").read_bytes()
    assert len(raw) == 32 * 500
    pos, scale, rgba, quat = _decode_splat(raw)
    # records are reordered (most important first): match them to the map by their exact positions
    means = v.means.numpy()
    order_map, order_file = np.lexsort(means.T[::-1]), np.lexsort(pos.T[::-1])
    np.testing.assert_array_equal(pos[order_file], means[order_map])
    np.testing.assert_array_equal(scale[order_file], v.scales.numpy()[order_map])
    np.testing.assert_allclose(rgba[order_file, :3], v.colors.numpy()[order_map], atol=0.5 / 255 + 1e-9)
    np.testing.assert_allclose(rgba[order_file, 3], v.opacities.numpy()[order_map], atol=0.5 / 255 + 1e-9)
    q = v.quats.numpy().astype(np.float64)[order_map]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(quat[order_file], np.minimum(q, 127 / 128), atol=0.5 / 128 + 1e-9)
    # importance order: the map's volume * alpha (float64), in file order, never increases
    map_of_record = np.empty(500, np.int64)
    map_of_record[order_file] = order_map
    imp = np.prod(v.scales.numpy().astype(np.float64), 1) * v.opacities.numpy().astype(np.float64)
    assert np.all(np.diff(imp[map_of_record]) <= 0)
    assert read_splat(tmp_path / "a.splat").shape == (500,)


def test_splat_of_empty_map_is_an_empty_file(tmp_path):
    write_splat(tmp_path / "e.splat", _view(m=0))
    assert (tmp_path / "e.splat").read_bytes() == b""
    assert read_splat(tmp_path / "e.splat").shape == (0,)
    (tmp_path / "bad.splat").write_bytes(b"x" * 33)
    with pytest.raises(StateError, match="32-byte"):
        read_splat(tmp_path / "bad.splat")


def test_concurrent_writes_to_one_path_never_tear(tmp_path):
    """Writers of one path race; the file always parses as one complete export (rename, not overwrite)."""
    plyfile = pytest.importorskip("plyfile")
    views = [_view(m=2000 + 500 * i, seed=10 + i) for i in range(4)]
    errors = []

    def work(i):
        try:
            for _ in range(3):
                write_ply(tmp_path / "same.ply", views[i], semantics=bool(i % 2))
                write_splat(tmp_path / "same.splat", views[i])
                el = plyfile.PlyData.read(str(tmp_path / "same.ply"))["vertex"]
                assert el.count in {len(w) for w in views}
                assert len((tmp_path / "same.splat").read_bytes()) in {32 * len(w) for w in views}
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert sorted(p.name for p in tmp_path.iterdir()) == ["same.ply", "same.splat"]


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
