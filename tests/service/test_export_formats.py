"""Exports over REST that third-party 3DGS readers load: plain PLY (plyfile + gsply), .splat records, zip;
empty maps; concurrent exports of one session; ``embodiedsplat-client stream`` output a shell can capture."""

from __future__ import annotations

import io
import json
import threading
import time
import zipfile

import numpy as np
import pytest
from embodiedsplat_client import encode_frame
from embodiedsplat_client.cli import main as cli_main
from svc_helpers import SPACE, D

SH_C0 = 0.28209479177387814
INRIA = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
         "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
plyfile = pytest.importorskip("plyfile")
gsply = pytest.importorskip("gsply")


def _frames(n=4, H=48, W=64, seed=0):
    """Random colour, a slanted depth ramp, a camera sliding sideways; 4 quadrant instances with basis features."""
    rng = np.random.default_rng(seed)
    ids = np.zeros((H, W), np.int32)
    ids[:, W // 2:] = 1
    ids[H // 2:, :] += 2
    for i in range(n):
        pose = np.eye(4)
        pose[0, 3] = 0.05 * i
        depth = (1.0 + 0.5 * np.linspace(0, 1, W)[None, :] + 0.05 * rng.random((H, W))).astype(np.float32)
        yield encode_frame(seq=i, pose=pose, intrinsics=(50.0, 50.0, W / 2, H / 2),
                           color=rng.integers(0, 256, (H, W, 3), dtype=np.uint8), depth=depth,
                           instance_ids=ids, instance_features=np.eye(D, dtype=np.float32)[[i % D, 1, 2, 3]],
                           embedding_space=SPACE)


@pytest.fixture(scope="module")
def mapped(server):
    from embodiedsplat_client import Client

    with Client(server.grpc_target, server.http_url) as c:
        s = c.create_session(name="exports")
        result = s.stream(_frames())
    assert not result.rejected
    g = server.manager.get(s.id).mapper.gaussians()
    assert len(g) > 100
    return s.id, g


def _get(client, sid, **params):
    r = client.http.get(f"/v1/sessions/{sid}/export", params=params)
    assert r.status_code == 200, r.text
    return r


def _check_gaussians(means, log_scales, logit_opacity, quats, f_dc, g):
    """Fields of a PLY (as stored: log scale, logit opacity, SH DC) against the map, in float64."""
    np.testing.assert_array_equal(means, g.means.numpy())
    np.testing.assert_allclose(np.exp(log_scales.astype(np.float64)), g.scales.numpy(), rtol=1e-6)
    np.testing.assert_allclose(1 / (1 + np.exp(-logit_opacity.astype(np.float64))), g.opacities.numpy(), atol=1e-6)
    np.testing.assert_array_equal(quats, g.quats.numpy())
    np.testing.assert_allclose(f_dc.astype(np.float64) * SH_C0 + 0.5, g.colors.numpy(), atol=1e-6)


def _check_ply_bytes(data: bytes, g, tmp_path, semantics: bool):
    path = tmp_path / f"check-{time.monotonic_ns()}.ply"
    path.write_bytes(data)
    el = plyfile.PlyData.read(str(path))["vertex"]
    names = [p.name for p in el.properties]
    assert {p.val_dtype for p in el.properties} == {"f4"}
    if semantics:
        assert names[:17] == INRIA and names[17] == "confidence" and "sem_idx_0" in names and "sem_w_0" in names
    else:
        assert names == INRIA
    v = el.data
    assert len(v) == len(g)
    if len(g):
        _check_gaussians(np.stack([v["x"], v["y"], v["z"]], 1), np.stack([v[f"scale_{i}"] for i in range(3)], 1),
                         v["opacity"], np.stack([v[f"rot_{i}"] for i in range(4)], 1),
                         np.stack([v[f"f_dc_{i}"] for i in range(3)], 1), g)
    d = gsply.plyread(str(path))  # the independent reader: same Gaussians, no NaN from a wrong stride
    assert d.means.shape == (len(g), 3)
    if len(g):
        _check_gaussians(d.means, d.scales, d.opacities, d.quats, d.sh0, g)
    return v


def test_default_ply_is_plain_inria(mapped, client, tmp_path):
    sid, g = mapped
    r = _get(client, sid)
    assert r.headers["content-type"] == "application/octet-stream" and f"{sid}.ply" in r.headers["content-disposition"]
    _check_ply_bytes(r.content, g, tmp_path, semantics=False)
    # the client library and CLI write the same file
    path = client.session(sid).export(tmp_path / "map.ply")
    assert path.read_bytes() == r.content


def test_ply_with_semantics_and_zip(mapped, server, client, tmp_path):
    sid, g = mapped
    v = _check_ply_bytes(_get(client, sid, semantics="true").content, g, tmp_path, semantics=True)
    slots = g.sem_idx.shape[1]
    live = g.sem_w.numpy() > 0
    assert live.any()
    np.testing.assert_array_equal(np.stack([v[f"sem_idx_{i}"] for i in range(slots)], 1),
                                  np.where(live, g.sem_idx.numpy(), -1))
    np.testing.assert_array_equal(np.stack([v[f"sem_w_{i}"] for i in range(slots)], 1), g.sem_w.numpy())
    z = zipfile.ZipFile(io.BytesIO(_get(client, sid, format="zip").content))
    assert sorted(z.namelist()) == ["codebook.npy", "meta.json", "point_cloud.ply"]
    _check_ply_bytes(z.read("point_cloud.ply"), g, tmp_path, semantics=True)  # always with semantics
    np.testing.assert_array_equal(np.load(io.BytesIO(z.read("codebook.npy"))), g.codebook.float().numpy())
    meta = json.loads(z.read("meta.json"))
    assert meta["num_gaussians"] == len(g) and meta["embedding_space"] == SPACE
    # sh_degree 3: 45 zero f_rest for fixed-degree readers; gsply sees degree 3
    r = _get(client, sid, sh_degree=3)
    (tmp_path / "d3.ply").write_bytes(r.content)
    d = gsply.plyread(str(tmp_path / "d3.ply"))
    assert d.shN.shape == (len(g), 15, 3) and not d.shN.any()
    np.testing.assert_array_equal(d.means, g.means.numpy())
    for bad in ({"sh_degree": 4}, {"format": "obj"}, {"semantics": "maybe"}):
        r = client.http.get(f"/v1/sessions/{sid}/export", params=bad)
        assert r.status_code == 422, (bad, r.text)


def _decode_splat(raw: bytes):
    """The published 32-byte record layout, by byte offsets."""
    assert len(raw) % 32 == 0
    rec = np.frombuffer(raw, np.uint8).reshape(-1, 32)
    return (rec[:, 0:12].copy().view("<f4"), rec[:, 12:24].copy().view("<f4"),
            rec[:, 24:28].astype(np.float64) / 255, (rec[:, 28:32].astype(np.float64) - 128) / 128)


def test_splat_export_matches_map(mapped, client):
    sid, g = mapped
    r = _get(client, sid, format="splat")
    assert f"{sid}.splat" in r.headers["content-disposition"]
    pos, scale, rgba, quat = _decode_splat(r.content)
    assert len(pos) == len(g)
    means = g.means.numpy()
    assert len(np.unique(means, axis=0)) == len(g)  # positions identify the Gaussians (records are reordered)
    om, of = np.lexsort(means.T[::-1]), np.lexsort(pos.T[::-1])
    np.testing.assert_array_equal(pos[of], means[om])
    np.testing.assert_array_equal(scale[of], g.scales.numpy()[om])
    np.testing.assert_allclose(rgba[of, :3], g.colors.numpy()[om], atol=0.5 / 255 + 1e-9)
    np.testing.assert_allclose(rgba[of, 3], g.opacities.numpy()[om], atol=0.5 / 255 + 1e-9)
    q = g.quats.numpy().astype(np.float64)[om]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(quat[of], np.minimum(q, 127 / 128), atol=0.5 / 128 + 1e-9)


def test_export_of_empty_map(client, tmp_path):
    s = client.create_session(name="empty")
    for semantics in ("false", "true"):
        r = _get(client, s.id, semantics=semantics)
        (tmp_path / "e.ply").write_bytes(r.content)
        assert plyfile.PlyData.read(str(tmp_path / "e.ply"))["vertex"].count == 0
        assert gsply.plyread(str(tmp_path / "e.ply")).means.shape == (0, 3)
    assert _get(client, s.id, format="splat").content == b""
    z = zipfile.ZipFile(io.BytesIO(_get(client, s.id, format="zip").content))
    (tmp_path / "z.ply").write_bytes(z.read("point_cloud.ply"))
    assert plyfile.PlyData.read(str(tmp_path / "z.ply"))["vertex"].count == 0
    assert json.loads(z.read("meta.json"))["num_gaussians"] == 0


def test_concurrent_exports_of_one_session_each_parse(mapped, server, client, tmp_path):
    sid, g = mapped
    results, errors = {}, []

    def work(i, fmt):
        try:
            results[i] = (fmt, client.http.get(f"/v1/sessions/{sid}/export", params={"format": fmt}))
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    fmts = ["ply", "splat", "zip"] * 3
    threads = [threading.Thread(target=work, args=(i, f)) for i, f in enumerate(fmts)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(results) == len(fmts), errors
    for i, (fmt, r) in results.items():
        assert r.status_code == 200, r.text
        if fmt == "ply":
            _check_ply_bytes(r.content, g, tmp_path, semantics=False)
        elif fmt == "splat":
            assert len(r.content) == 32 * len(g)
            np.testing.assert_array_equal(np.sort(_decode_splat(r.content)[0], axis=0), np.sort(g.means.numpy(), 0))
        else:
            z = zipfile.ZipFile(io.BytesIO(r.content))
            assert z.testzip() is None
            _check_ply_bytes(z.read("point_cloud.ply"), g, tmp_path, semantics=True)
    # every export file is removed once sent (background task after the response)
    export_dir = server.service.settings.export_dir
    deadline = time.monotonic() + 30
    while any(export_dir.iterdir()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(export_dir.iterdir()), list(export_dir.iterdir())


def _seven_scenes_folder(root, n=3, H=48, W=64):
    from PIL import Image

    rng = np.random.default_rng(1)
    root.mkdir()
    for i in range(n):
        stem = root / f"frame-{i:06d}"
        Image.fromarray(rng.integers(0, 256, (H, W, 3), dtype=np.uint8)).save(f"{stem}.color.png")
        Image.fromarray(np.full((H, W), 1500, np.uint16)).save(f"{stem}.depth.png")
        np.savetxt(f"{stem}.pose.txt", np.eye(4))
    return root


def test_cli_stream_prints_the_id_alone(server, client, tmp_path, capsys):
    folder = _seven_scenes_folder(tmp_path / "scene")
    argv = ["--grpc", server.grpc_target, "--http", server.http_url, "stream", str(folder), "--no-progress"]
    assert cli_main(argv) == 0
    out, err = capsys.readouterr()
    sid = out.strip()
    assert out == sid + "\n" and sid  # ID=$(embodiedsplat-client stream ...) gets exactly the id
    assert client.session(sid).stats()["frames_received"] == 3
    assert '"frames_received": 3' in err  # the stats went to stderr
    assert cli_main(argv + ["--json"]) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert len(lines) == 2 and lines[0] != sid
    stats = json.loads(lines[1])
    assert stats["frames_received"] == 3 and set(stats) == set(client.session(lines[0]).stats())


def test_sweep_removes_only_stale_export_files(tmp_path):
    import os

    from embodiedsplat_server.exports import STALE_AFTER_S, sweep_stale

    old, fresh, other = tmp_path / ".export-a-1.ply", tmp_path / ".export-b-2.zip", tmp_path / "keep.ply"
    for p in (old, fresh, other):
        p.write_bytes(b"x")
    now = time.time()
    os.utime(old, (now - STALE_AFTER_S - 5, now - STALE_AFTER_S - 5))
    os.utime(other, (now - STALE_AFTER_S - 5, now - STALE_AFTER_S - 5))
    assert sweep_stale(tmp_path, now=now) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [".export-b-2.zip", "keep.ply"]
