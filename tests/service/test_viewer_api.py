"""The viewer's routes on loopback: ``GET .../splat`` and ``POST .../scores`` (per-Gaussian uint8 scores in
the order of the ``.splat`` records), the static page at ``/viewer``, and the bundle being current."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
from embodiedsplat_client import Client, iter_dataset
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.viewer_api import STATIC_DIR, quantise_scores
from svc_helpers import D, settings, with_perception

from embodiedsplat.io.packed_splat import gaussians_to_packed, packed_to_arrays
from embodiedsplat.io.ply import view_arrays
from embodiedsplat.io.splat import SPLAT_DTYPE

N = 12
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def kitchen(server, redkitchen_dir):
    with Client(server.grpc_target, server.http_url) as c:
        s = c.create_session(name="viewer-api")
        result = s.stream(with_perception(iter_dataset(redkitchen_dir, limit=N)), total=N)
    assert not result.rejected
    return s.id


def test_splat_route_is_the_splat_export_with_a_revision(kitchen, server):
    base = f"{server.http_url}/v1/sessions/{kitchen}"
    a, b = httpx.get(f"{base}/splat"), httpx.get(f"{base}/splat")
    assert a.status_code == 200 and a.headers["content-type"] == "application/octet-stream"
    export = httpx.get(f"{base}/export", params={"format": "splat"})
    assert a.content == b.content == export.content
    m = server.manager.get(kitchen).num_gaussians
    assert len(a.content) == 32 * m > 0 and a.headers["x-num-gaussians"] == str(m)
    # the same map: the same revision (frames processed, CRC of the bytes)
    assert a.headers["x-map-revision"] == b.headers["x-map-revision"]
    rev = server.manager.get(kitchen).mapper.revision
    assert re.fullmatch(rf"{rev}-[0-9a-f]{{8}}", a.headers["x-map-revision"]), a.headers["x-map-revision"]


def test_scores_follow_the_splat_records_order(kitchen, server):
    base = f"{server.http_url}/v1/sessions/{kitchen}"
    rng = np.random.default_rng(7)
    q = rng.normal(size=D)  # a random direction: many distinct scores, not the quadrant basis
    r = httpx.post(f"{base}/scores", json={"embedding": q.tolist()})
    assert r.status_code == 200, r.text
    splat = httpx.get(f"{base}/splat")
    assert r.headers["x-map-revision"] == splat.headers["x-map-revision"]
    records = np.frombuffer(splat.content, SPLAT_DTYPE)
    got = np.frombuffer(r.content, np.uint8)
    assert got.shape == records.shape
    lo, hi = float(r.headers["x-score-min"]), float(r.headers["x-score-max"])
    # reference: float64 cosine of each Gaussian, joined to the records by position (not by index)
    mapper = server.manager.get(kitchen).mapper
    unit = torch.tensor(q / np.linalg.norm(q), dtype=torch.float32)
    ref = mapper.query(unit).double().numpy()
    means = mapper.gaussians().means.detach().numpy().astype("<f4")
    by_pos: dict[bytes, list[float]] = {}
    for p, s in zip(means, ref, strict=True):
        by_pos.setdefault(p.tobytes(), []).append(s)
    assert lo == pytest.approx(ref.min(), abs=1e-5) and hi == pytest.approx(ref.max(), abs=1e-5) and hi > lo
    checked = 0
    for rec, g in zip(records, got, strict=True):
        hits = by_pos[rec["position"].astype("<f4").tobytes()]
        if len(hits) != 1:  # two Gaussians at one position: either may be this record
            continue
        expect = 255 * (hits[0] - lo) / (hi - lo)
        assert abs(int(g) - expect) <= 0.51 + 1e-6 * 255, (g, expect)
        checked += 1
    assert checked >= 0.99 * len(records)
    # the four quadrant features (svc_helpers) score four different values under a random direction: a record
    # paired with another Gaussian's score would fail above
    assert len(np.unique(got)) >= 4


def test_scores_bad_requests(kitchen, server):
    base = f"{server.http_url}/v1/sessions/{kitchen}"
    for body, status, field in [
        ({}, 422, ""), ({"text": "chair", "embedding": [1.0] * D}, 422, ""),
        ({"embedding": [0.0] * D}, 422, "embedding"),
        ({"embedding": [1.0] * (D + 1)}, 409, None),
        ({"text": "chair"}, 409, "text"),  # supplied perception: no text encoder
        ({"text": "x" * 1001}, 422, "text"),
    ]:
        r = httpx.post(f"{base}/scores", json=body)
        assert r.status_code == status, (body, r.text)
        assert r.headers["content-type"] == "application/problem+json"
        if field:
            assert r.json()["field"] == field, r.json()
    assert httpx.post(f"{server.http_url}/v1/sessions/nope/scores", json={"embedding": [1.0] * D}).status_code == 404
    assert httpx.get(f"{server.http_url}/v1/sessions/nope/splat").status_code == 404


def test_quantise_scores():
    rng = np.random.default_rng(0)
    s = rng.normal(size=1000)
    q, lo, hi = quantise_scores(s)
    assert q.dtype == np.uint8 and (lo, hi) == (s.min(), s.max()) and q.min() == 0 and q.max() == 255
    np.testing.assert_allclose(lo + q / 255 * (hi - lo), s, atol=0.5 / 255 * (hi - lo) + 1e-12)
    q, lo, hi = quantise_scores(np.full(5, 0.3))
    assert q.tolist() == [0] * 5 and lo == hi == 0.3
    assert quantise_scores(np.zeros(0))[0].shape == (0,)


def test_page_is_public_data_is_not(tmp_path):
    with ServiceThread(settings(tmp_path, api_keys=["k"], mapper="noop")) as svc:
        base = svc.http_url
        r = httpx.get(f"{base}/viewer", follow_redirects=True)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert '<script type="module" src="viewer.js">' in r.text
        js = httpx.get(f"{base}/viewer/viewer.js")
        assert js.status_code == 200 and "javascript" in js.headers["content-type"] and len(js.content) > 100_000
        with Client(svc.grpc_target, base, api_key="k") as c:
            sid = c.create_session().id
        assert httpx.get(f"{base}/v1/sessions/{sid}/splat").status_code == 401
        auth = {"Authorization": "Bearer k"}
        r = httpx.get(f"{base}/v1/sessions/{sid}/splat", headers=auth)
        assert r.status_code == 409 and "noop" in r.json()["detail"]


def test_shipped_bundle_is_current():
    """Like ``client/gen_proto.py --check``: the bundle's recorded source hash is that of web/viewer/."""
    spec = importlib.util.spec_from_file_location("check_bundle", REPO / "web" / "viewer" / "check_bundle.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.STATIC == STATIC_DIR
    assert mod.check_hash() == []
    html = (STATIC_DIR / "index.html").read_text()
    assert "http://" not in html and "https://" not in html  # nothing from a CDN: the page works offline


def packed(body: bytes) -> np.ndarray:
    return np.frombuffer(body, "<u4").reshape(-1, 4)


def origin_of(r: httpx.Response) -> np.ndarray:
    return np.array([float(v) for v in r.headers["x-origin"].split(",")])


def apply_delta(records: np.ndarray, body: bytes, m: int) -> np.ndarray:
    """A page's map after an ``X-Update: delta`` body (the format of docs/service.md), in Python."""
    n = int(np.frombuffer(body[:4], "<u4")[0])
    idx = np.frombuffer(body[4:4 + 4 * n], "<u4").astype(np.int64)
    rec = packed(body[4 + 4 * n:])
    assert len(rec) == n and (np.diff(idx) > 0).all() and (idx < m).all()
    out = np.zeros((m, 4), "<u4")
    keep = min(m, len(records))
    out[:keep] = records[:keep]
    out[idx] = rec
    return out


def test_updates_send_only_what_changed_since_the_pages_revision(client, server, redkitchen_dir):
    s = client.create_session(name="viewer-delta")
    base = f"{server.http_url}/v1/sessions/{s.id}"
    # one 7-Scenes frame every 38: each a keyframe; a keyframe fuses into ~40k Gaussians it overlaps and adds
    # ~30k: a delta is smaller than the full map once the map holds a few keyframes
    for start in range(0, 190, 38):
        assert not s.stream(with_perception(iter_dataset(redkitchen_dir, start=start, limit=1)), total=1).rejected
    first = httpx.get(f"{base}/splat/updates")
    assert first.status_code == 200 and first.headers["x-update"] == "full"
    page = packed(first.content)
    # store order, record i = Gaussian i: the packed encoding of the map, within its bounds of the floats
    g = server.manager.get(s.id).mapper.gaussians()
    words, origin = gaussians_to_packed(g)
    assert (origin_of(first) == origin).all() and page.tobytes() == words.tobytes()
    a, ref = packed_to_arrays(page, origin), view_arrays(g)
    off = np.abs(ref["means"].astype(np.float64) - origin)
    assert (np.abs(a["means"] - ref["means"]) <= off * 2.0 ** -11 + 2.0 ** -25).all()
    np.testing.assert_allclose(a["colors"], np.clip(ref["colors"], 0, 1), atol=0.5 / 255 + 1e-6)
    assert len(first.content) == 16 * len(ref["means"]) == len(httpx.get(f"{base}/splat").content) // 2
    rev = first.headers["x-map-revision"]
    same = httpx.get(f"{base}/splat/updates", params={"since": rev})
    assert same.headers["x-update"] == "delta" and same.content == b"\0\0\0\0"  # nothing changed
    assert not s.stream(with_perception(iter_dataset(redkitchen_dir, start=190, limit=1)), total=1).rejected
    delta = httpx.get(f"{base}/splat/updates", params={"since": rev})
    assert delta.headers["x-update"] == "delta" and delta.headers["x-base-revision"] == rev
    m = int(delta.headers["x-num-gaussians"])
    full = httpx.get(f"{base}/splat/updates")
    assert full.headers["x-update"] == "full" and full.headers["x-map-revision"] == delta.headers["x-map-revision"]
    assert m != len(page)
    assert apply_delta(page, delta.content, m).tobytes() == full.content  # the page's map == the server's
    assert delta.headers["x-origin"] == full.headers["x-origin"] == first.headers["x-origin"]
    assert 0 < len(delta.content) < 0.5 * len(full.content), (len(delta.content), len(full.content))
    # a revision the server no longer keeps (or never sent): the full map
    assert httpx.get(f"{base}/splat/updates", params={"since": "1-00000000"}).headers["x-update"] == "full"
    # the scores in the same (store) order and revision
    q = np.random.default_rng(1).normal(size=D)
    sc = httpx.post(f"{base}/scores", params={"order": "store"}, json={"embedding": q.tolist()})
    assert sc.status_code == 200 and sc.headers["x-map-revision"] == full.headers["x-map-revision"]
    mapper = server.manager.get(s.id).mapper
    ref = mapper.query(torch.tensor(q / np.linalg.norm(q), dtype=torch.float32)).double().numpy()
    lo, hi = float(sc.headers["x-score-min"]), float(sc.headers["x-score-max"])
    got = np.frombuffer(sc.content, np.uint8)
    assert np.abs(got - 255 * (ref - lo) / (hi - lo)).max() <= 0.51 + 1e-3  # record i = Gaussian i
    assert httpx.post(f"{base}/scores", params={"order": "x"}, json={"embedding": q.tolist()}).status_code == 422


def test_keyframes_are_the_cameras_of_the_stream(client, server, redkitchen_dir):
    s = client.create_session(name="viewer-cams")
    frames = list(with_perception(iter_dataset(redkitchen_dir, limit=40)))
    result = s.stream(frames, total=40)
    keys = [f for f, a in zip(frames, result.acks, strict=True) if a.keyframe]
    r = httpx.get(f"{server.http_url}/v1/sessions/{s.id}/keyframes")
    assert r.status_code == 200, r.text
    cams = r.json()["keyframes"]
    assert r.json()["num_keyframes"] == len(cams) == len(keys) >= 2
    for cam, f in zip(cams, keys, strict=True):
        np.testing.assert_allclose(np.array(cam["pose"]), np.array(f.pose, dtype=np.float64).reshape(4, 4),
                                   atol=1e-5)
        # the strided grid keeps the frame's field of view
        assert cam["fy"] / cam["height"] == pytest.approx(f.intrinsics.fy / 480, rel=0.02)  # 7-Scenes: 640 x 480
    # the stream's current camera: the last frame's pose (frame 39 is no keyframe), the last keyframe's lens
    cur = r.json()["current"]
    assert not result.acks[-1].keyframe
    np.testing.assert_allclose(np.array(cur["pose"]), np.array(frames[-1].pose, dtype=np.float64).reshape(4, 4),
                               atol=1e-5)
    assert {k: v for k, v in cur.items() if k != "pose"} == {k: v for k, v in cams[-1].items() if k != "pose"}


def test_classes_of_ranks_the_classes_of_a_clicked_gaussian(kitchen, server):
    """The top classes of a few Gaussians are the rows of the mapper's class probabilities, ranked."""
    base = f"{server.http_url}/v1/sessions/{kitchen}"
    mapper = server.manager.get(kitchen).mapper
    m = len(mapper)
    rng = np.random.default_rng(3)
    classes = rng.normal(size=(6, D))
    unit = torch.tensor(classes / np.linalg.norm(classes, axis=1, keepdims=True), dtype=torch.float32)
    probs = mapper.classify(unit, return_probs=True).double().numpy()
    labels, _ = mapper.classify(unit)
    live = np.nonzero(probs.sum(1) > 0)[0]
    dead = np.nonzero(probs.sum(1) == 0)[0]
    assert len(live) > 10
    idx = [int(live[i]) for i in (0, len(live) // 3, len(live) // 2, -1)] + [int(i) for i in dead[:1]]
    r = httpx.post(f"{base}/classes_of", json={"embeddings": classes.tolist(), "indices": idx, "top_k": 3})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["num_gaussians"] == m and [g["index"] for g in out["gaussians"]] == idx
    for g in out["gaussians"]:
        row = probs[g["index"]]
        if g["index"] in dead:  # no semantics: nothing to rank
            assert not g["semantic"] and g["top"] == []
            continue
        assert g["semantic"] and len(g["top"]) == 3
        got = [t["prob"] for t in g["top"]]
        assert got == sorted(got, reverse=True)
        np.testing.assert_allclose(got, np.sort(row)[::-1][:3], atol=1e-5)
        assert [t["class"] for t in g["top"]] == [str(t["class_index"]) for t in g["top"]]
        assert abs(row[g["top"][0]["class_index"]] - row.max()) < 1e-6
        assert g["top"][0]["class_index"] == int(labels[g["index"]]) or row.max() - np.sort(row)[-2] < 1e-5
    for body, status, field in [
        ({"embeddings": classes.tolist(), "indices": [m]}, 422, "indices"),
        ({"embeddings": classes.tolist(), "indices": list(range(33))}, 422, "indices"),
        ({"embeddings": classes.tolist(), "indices": []}, 422, "indices"),
        ({"embeddings": classes.tolist(), "indices": [-1]}, 422, "indices"),
        ({"indices": [0]}, 422, ""),
        ({"embeddings": [[1.0] * (D + 1)], "indices": [0]}, 409, None),
        ({"classes": ["chair"], "indices": [0]}, 409, "text"),  # supplied perception: no text encoder
    ]:
        r = httpx.post(f"{base}/classes_of", json=body)
        assert r.status_code == status, (body, r.text)
        if field:
            assert r.json()["field"].split(".")[0] == field, r.json()  # e.g. indices.0
