"""POST /v1/sessions/{id}/render on loopback: a real 7-Scenes map rendered back into its keyframes."""

from __future__ import annotations

import io
import json
import threading

import msgpack
import numpy as np
import pytest
from embodiedsplat_client import Client, iter_dataset
from embodiedsplat_client.cli import main as cli_main
from PIL import Image
from svc_helpers import D, with_perception

from embodiedsplat.datasets import SevenScenesDataset

N = 20          # frames 0..19: quadrant q of every frame carries feature e_q (svc_helpers.quadrant_perception)
W, H = 320, 240  # half resolution: quick on two cores
PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def kitchen(server, redkitchen_dir):
    """(session id, a keyframe's seq, that engine Frame) of a map of the first N frames."""
    with Client(server.grpc_target, server.http_url) as c:
        s = c.create_session(name="render")
        result = s.stream(with_perception(iter_dataset(redkitchen_dir, limit=N)), total=N)
    assert not result.rejected
    keys = [a.seq for a in result.acks if a.keyframe]
    assert keys and keys[0] == 0
    seq = keys[-1]
    return s.id, seq, SevenScenesDataset(redkitchen_dir)[seq]


def camera(frame) -> dict:
    k = frame.intrinsics.scaled(0.5)
    return {"pose": frame.pose.numpy(), "intrinsics": (k.fx, k.fy, k.cx, k.cy), "width": W, "height": H}


def body(frame, **kw) -> dict:
    k = frame.intrinsics.scaled(0.5)
    return {"pose": frame.pose.numpy().tolist(), "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
            "width": W, "height": H} | kw


def reference(frame) -> tuple[np.ndarray, np.ndarray]:
    """The frame at half resolution: colour [H, W, 3] float in [0, 1] (2x2 mean), depth [H, W] metres."""
    rgb = frame.rgb.numpy().astype(np.float64) / 255
    rgb = rgb.reshape(H, 2, W, 2, 3).mean((1, 3))
    return rgb, frame.depth.numpy()[::2, ::2]  # depth at (2i, 2j) ~ the centre of the half-res pixel


def test_rgb_and_depth_reproduce_the_keyframe(kitchen, client, record_property):
    sid, _, frame = kitchen
    s = client.session(sid)
    rgb = s.render(**camera(frame), mode="rgb")
    assert rgb.media_type == "image/png" and rgb.image.shape == (H, W, 3) and rgb.image.dtype == np.uint8
    depth = s.render(**camera(frame), mode="depth")
    with Image.open(io.BytesIO(depth.content)) as im:
        assert im.mode.startswith("I")  # a 16-bit grey PNG
    mm = depth.image
    assert mm.shape == (H, W) and mm.dtype == np.uint16
    ref_rgb, ref_depth = reference(frame)
    valid = (ref_depth > 0) & (mm > 0)
    assert valid.mean() > 0.6, valid.mean()
    mse = ((rgb.image / 255.0 - ref_rgb) ** 2)[valid].mean()
    psnr = -10 * np.log10(mse)
    err = np.abs(mm / 1000.0 - ref_depth)[valid]
    record_property("psnr", psnr)
    record_property("depth_median_abs_m", float(np.median(err)))
    assert psnr > 15.0, psnr
    assert np.median(err) < 0.05, np.median(err)
    # the raw arrays agree with the PNGs
    raw = s.render(**camera(frame), mode="depth", raw=True)
    assert raw.media_type == "application/x-npy" and raw.image.dtype == np.float32
    np.testing.assert_allclose(np.rint(raw.image * 1000), mm, atol=1)
    # another pose gives another image (the endpoint does use the pose)
    moved = frame.pose.numpy().copy()
    moved[:3, 3] += moved[:3, 2] * -1.0  # one metre back along the optical axis
    far = s.render(**(camera(frame) | {"pose": moved}), mode="depth", raw=True).image
    both = valid & (far > 0)
    assert both.mean() > 0.3 and np.median((far - raw.image)[both]) > 0.5


def quadrants(values: np.ndarray) -> list[np.ndarray]:
    """TL, TR, BL, BR quadrants without a 20-pixel band around the borders (instances 0, 1, 2, 3)."""
    m = 20
    return [values[:H // 2 - m, :W // 2 - m], values[:H // 2 - m, W // 2 + m:],
            values[H // 2 + m:, :W // 2 - m], values[H // 2 + m:, W // 2 + m:]]


def test_heatmap_follows_the_supplied_semantics(kitchen, client):
    sid, _, frame = kitchen
    s = client.session(sid)
    png = s.render(**camera(frame), mode="heatmap", embedding=np.eye(D)[0])
    assert png.image.shape == (H, W, 3) and png.image.dtype == np.uint8
    lo, hi = png.score_range
    assert png.headers["x-colormap"] == "turbo" and -1 <= lo < hi <= 1
    raw = s.render(**camera(frame), mode="heatmap", embedding=np.eye(D)[0], raw=True).image
    assert raw.shape == (H, W) and raw.dtype == np.float32
    covered = np.isfinite(raw)
    assert covered.mean() > 0.6 and (np.abs(raw[covered]) <= 1 + 1e-5).all()
    # the default range: the 2nd..98th percentile of the covered pixels (outliers do not set the ends)
    p2, p98 = np.percentile(raw[covered], [2, 98])
    assert (lo, hi) == (pytest.approx(p2, abs=1e-5), pytest.approx(p98, abs=1e-5))
    assert png.headers["x-score-range"] == "percentiles-2-98"
    (tl, *others) = [np.nanmean(q) for q in quadrants(raw)]
    assert tl > 0.8 and max(others) < 0.3, (tl, others)   # e_0 lives in the top-left instance
    assert (png.image[~covered] == 0).all()
    # a fixed score range; msgpack carries the same array
    fixed = s.render(**camera(frame), mode="heatmap", embedding=np.eye(D)[0], score_range=(0.0, 1.0))
    assert fixed.score_range == (0.0, 1.0) and fixed.headers["x-score-range"] == "request"
    r = client.http.post(f"/v1/sessions/{sid}/render", json=body(frame, mode="heatmap", embedding=[1.0] + [0.0] * 7),
                         headers={"Accept": "application/vnd.msgpack"})
    m = msgpack.unpackb(r.content)
    arr = np.frombuffer(m["data"], m["dtype"]).reshape(m["shape"])
    np.testing.assert_array_equal(arr, raw)


def test_labels_follow_the_supplied_semantics(kitchen, client):
    sid, _, frame = kitchen
    out = client.session(sid).render(**camera(frame), mode="labels", embeddings=np.eye(D)[:4])
    lab = out.image
    assert lab.shape == (H, W) and lab.dtype == np.uint8 and out.headers["x-num-classes"] == "4"
    assert set(np.unique(lab)) <= {0, 1, 2, 3, 4}
    for q, part in enumerate(quadrants(lab)):
        assert (part == q + 1).mean() > 0.8, (q, np.bincount(part.ravel(), minlength=5))
    assert (lab == 0).mean() < 0.4


@pytest.mark.parametrize(("change", "status", "field"), [
    ({"pose": np.diag([1.0, 2.0, 1.0, 1.0]).tolist()}, 422, "pose"),           # not orthonormal
    ({"pose": np.diag([1.0, 1.0, -1.0, 1.0]).tolist()}, 422, "pose"),          # a reflection
    ({"pose": [[1.0, 0.0, 0.0]] * 4}, 422, "pose"),                           # 4x3
    ({"pose": [0.0] * 15}, 422, "pose"),
    ({"width": 5000}, 422, "width"),
    ({"height": 0}, 422, "height"),
    ({"mode": "normals"}, 422, "mode"),
    ({"mode": "heatmap"}, 422, "text"),                                        # neither text nor embedding
    ({"mode": "heatmap", "text": "mug", "embedding": [1.0] * D}, 422, "text"),  # both
    ({"mode": "labels"}, 422, "classes"),
    ({"mode": "heatmap", "embedding": [1.0, 0.0, 0.0]}, 422, "embedding"),    # the map's features have D = 8
    ({"mode": "labels", "embeddings": [[0.0] * D]}, 422, "embeddings"),        # a zero vector
    ({"mode": "heatmap", "text": "a mug"}, 409, "text"),                       # no text encoder on this server
    ({"intrinsics": {"fx": -5.0, "fy": 290.0, "cx": 160.0, "cy": 120.0}}, 422, "intrinsics.fx"),
    ({"intrinsics": {"fx": 290.0, "fy": 290.0, "cx": 160.0}}, 422, "intrinsics.cy"),
    ({"mode": "heatmap", "embedding": [1.0] * D, "score_range": [1.0, 0.0]}, 422, "score_range"),
    ({"background": [0.0, 2.0, 0.0]}, 422, "background"),
])
def test_bad_requests_are_problems_naming_the_field(kitchen, client, change, status, field):
    sid, _, frame = kitchen
    r = client.http.post(f"/v1/sessions/{sid}/render", json=body(frame, **change))
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM
    problem = r.json()
    assert problem["status"] == status and problem["field"] == field, problem
    assert field.split(".")[-1] in problem["detail"]


def test_size_cap_and_unknown_session(kitchen, server, client):
    sid, _, frame = kitchen
    settings = server.manager.settings
    old = settings.max_render_pixels
    settings.max_render_pixels = 100 * 100
    try:
        r = client.http.post(f"/v1/sessions/{sid}/render", json=body(frame))
    finally:
        settings.max_render_pixels = old
    p = r.json()
    assert r.status_code == 422 and p["field"] == "width" and "10000" in p["detail"] and "76800" in p["detail"]
    r = client.http.post("/v1/sessions/nope/render", json=body(frame))
    assert r.status_code == 404 and r.headers["content-type"] == PROBLEM
    empty = client.create_session()
    r = client.http.post(f"/v1/sessions/{empty.id}/render", json=body(frame, mode="heatmap", embedding=[1.0] * D))
    assert r.status_code == 409 and "no semantic features" in r.json()["detail"]
    black = empty.render(**camera(frame))  # an empty map renders the background
    assert black.image.shape == (H, W, 3) and black.image.max() == 0 and black.headers["x-num-gaussians"] == "0"
    spec = client.http.get("/openapi.json").json()
    req = spec["components"]["schemas"]["RenderRequest"]["properties"]
    assert {"pose", "intrinsics", "width", "height", "mode", "text", "classes"} <= set(req)
    assert "/v1/sessions/{sid}/render" in spec["paths"]


def test_cli_render_writes_a_png(kitchen, server, redkitchen_dir, tmp_path, capsys):
    sid, seq, frame = kitchen
    k = frame.intrinsics.scaled(0.5)
    out = tmp_path / "view.png"
    rc = cli_main(["--grpc", server.grpc_target, "--http", server.http_url, "render", sid, str(out),
                   "--pose-file", str(redkitchen_dir / f"frame-{seq:06d}.pose.txt"), "--mode", "labels",
                   "--intrinsics", str(k.fx), str(k.fy), str(k.cx), str(k.cy), "--size", str(W), str(H),
                   "--classes", "a", "b"])
    assert rc == 1  # class names need a text encoder: a clear error, not a crash
    assert "409" in capsys.readouterr().err
    rc = cli_main(["--grpc", server.grpc_target, "--http", server.http_url, "render", sid, str(out),
                   "--pose-file", str(redkitchen_dir / f"frame-{seq:06d}.pose.txt"),
                   "--intrinsics", str(k.fx), str(k.fy), str(k.cx), str(k.cy), "--size", str(W), str(H)])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    assert info["shape"] == [H, W, 3] and info["media_type"] == "image/png"
    with Image.open(out) as im:
        assert im.size == (W, H) and im.mode == "RGB"


def test_render_while_ingesting(client, redkitchen_dir):
    """A session renders while frames stream into it (the map is copied under the lock, rendered outside)."""
    frames = list(with_perception(iter_dataset(redkitchen_dir, limit=8)))
    first = SevenScenesDataset(redkitchen_dir)[0]
    s = client.create_session()
    s.stream(frames[:1])
    done, out = threading.Event(), {}

    def ingest():
        out["result"] = s.stream(frames[1:])
        done.set()

    t = threading.Thread(target=ingest)
    t.start()
    renders = 0
    while not done.is_set() or renders == 0:
        assert (s.render(**camera(first), mode="depth").image > 0).mean() > 0.5
        renders += 1
    t.join()
    assert len(out["result"].acks) == 7 and not out["result"].rejected and renders >= 1
