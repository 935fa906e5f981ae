"""The /viewer page in a real browser: Debian's headless Chromium driven by Playwright (the system browser:
nothing is downloaded), WebGL on SwiftShader, against a live server on loopback streaming 7-Scenes frames.

Screenshots go to a temporary folder; its path is printed (``pytest -s`` shows it, ``-rA`` too).
"""

from __future__ import annotations

import base64
import io
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from embodiedsplat_client import Client, iter_dataset
from embodiedsplat_server.app import ServiceThread
from PIL import Image
from svc_helpers import D, settings, with_perception

CHROMIUM = os.environ.get("EMBODIEDSPLAT_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
if not Path(CHROMIUM).is_file():
    pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium; .ci/run installs it)", allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed")

ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--no-sandbox"]
VIEWPORT = {"width": 960, "height": 600}
TIMEOUT_MS = 60_000  # first query: numba compiles the region boxes
SHOTS = Path(tempfile.mkdtemp(prefix="embodiedsplat-viewer-shots-"))


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        yield b
        b.close()


class Page:
    """A page with its console errors collected."""

    def __init__(self, browser, url: str, sid: str | None = None):
        self.page = browser.new_page(viewport=VIEWPORT)
        self.page.set_default_timeout(TIMEOUT_MS)  # a busy CI box: navigation and screenshots too
        self.errors: list[str] = []
        self.page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))
        self.page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))
        self.page.goto(f"{url}/viewer" + (f"/#{sid}" if sid else ""))  # the page selects the session of its URL

    def state(self, expr: str):
        return self.page.evaluate(f"(() => {{ const s = window.viewerState; return {expr}; }})()")

    def wait(self, expr: str, timeout: int = TIMEOUT_MS) -> None:
        try:
            self.page.wait_for_function(f"(() => {{ const s = window.viewerState; return {expr}; }})()",
                                        timeout=timeout)
        except sync_api.TimeoutError:
            said = self.page.evaluate("[...document.querySelectorAll('.msg, #status')].map((e) => e.textContent)")
            raise AssertionError(f"the page never had {expr}: page errors {self.state('s.errors')}, "
                                 f"console errors {self.errors}, messages {said}") from None

    def canvas(self, name: str | None = None) -> np.ndarray:
        """The map canvas as [H, W, 3] uint8 (its own pixels, read in the page); with ``name`` also saved,
        with a screenshot of the whole page beside it (path printed)."""
        url = self.page.evaluate("document.getElementById('canvas').toDataURL('image/png')")
        png = base64.b64decode(url.split(",", 1)[1])
        if name is not None:
            (SHOTS / f"{name}-canvas.png").write_bytes(png)
            self.page.screenshot(path=SHOTS / f"{name}-page.png")
            print(f"viewer screenshot: {SHOTS / f'{name}-page.png'}")
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def canvas_until(self, name: str, ok, timeout_s: float = 90.0) -> np.ndarray:
        """The canvas once ``ok(image)`` holds (Spark sorts and draws a new map over a few frames), saved."""
        deadline = time.monotonic() + timeout_s
        while not ok(img := self.canvas()) and time.monotonic() < deadline:
            self.page.wait_for_timeout(200)
        self.canvas(name)
        return img


BACKGROUND = np.array([0x15, 0x17, 0x1A], np.float64)  # the page's clear colour


def drawn(img: np.ndarray) -> tuple[float, float]:
    """(grey-level std, fraction of pixels off the background) of a canvas image."""
    grey = img.astype(np.float64).mean(-1)
    covered = np.abs(img.astype(np.float64) - BACKGROUND).max(-1) > 12
    return float(grey.std()), float(covered.mean())


def is_drawn(img: np.ndarray) -> bool:
    std, covered = drawn(img)
    return std > 15 and covered > 0.05


def assert_drawn(img: np.ndarray) -> None:
    """Splats on the canvas: grey-level spread and covered pixels well above a blank (uniform) canvas."""
    std, covered = drawn(img)
    assert std > 15, f"canvas looks blank (std {std:.1f})"
    assert covered > 0.05, f"only {covered:.1%} of the canvas differs from the background"


def stream(client: Client, sid: str, frames, n: int) -> int:
    result = client.session(sid).stream(with_perception(frames), total=n)
    assert not result.rejected
    return result.acks[-1].num_gaussians


def test_page_lists_draws_and_follows_a_live_session(server, browser, redkitchen_dir):
    with Client(server.grpc_target, server.http_url) as c:
        sid = c.create_session(name="viewer-live").id
        page = Page(browser, server.http_url)
        row = page.page.locator(f"tr[data-sid='{sid}']")
        row.wait_for(timeout=TIMEOUT_MS)
        assert row.locator("td").first.inner_text() == "viewer-live"
        row.click()
        # 7-Scenes keyframes of the stream 0, 1, ...: seq 0 and 38; frames 0-2 then 36-39 make the same two
        first = stream(c, sid, iter_dataset(redkitchen_dir, limit=3), 3)
        page.wait(f"s.loaded && s.loaded.count === {first}")
        loads = page.state("s.loads")
        page.page.evaluate("window.__sameDocument = true")
        assert_drawn(page.canvas_until("live-3-frames", is_drawn))
        m = stream(c, sid, iter_dataset(redkitchen_dir, start=36, limit=4), 4)
        assert m != first
        # the page follows the stream without a reload: the map of 7 frames replaces the first
        page.wait(f"s.loaded && s.loaded.count === {m}")
        assert page.page.evaluate("window.__sameDocument === true") and page.state("s.loads") > loads
        assert_drawn(page.canvas_until("live-7-frames", is_drawn))
        cells = row.locator("td").all_inner_texts()
        assert cells[1] == "7" and cells[2] == f"{m:,}", cells
        # the screenshot button saves the canvas as a PNG download
        with page.page.expect_download(timeout=TIMEOUT_MS) as dl:
            page.page.click("#screenshot")
        assert dl.value.suggested_filename == f"embodiedsplat-{sid}.png"
        shot = np.asarray(Image.open(dl.value.path()).convert("RGB"))
        size = page.page.evaluate("[document.getElementById('canvas').height, document.getElementById('canvas').width]")
        assert list(shot.shape[:2]) == size and is_drawn(shot)
        # the keyframe frustums and the stream's current camera (frame 39: no keyframe) beside them
        page.wait("s.current !== null && s.keyframes.length === 2")
        assert page.state("s.current.pose") != page.state("s.keyframes[1].pose")

        # a query (a raw vector: this server has no text encoder) recolours the splats and lists regions
        plain = page.canvas("before-query")
        page.page.fill("#query-text", str([1.0] + [0.0] * (D - 1)))
        page.page.click("#query-form button[type=submit]")
        page.wait("s.loaded && s.coloured === s.loaded.revision")
        page.page.locator("#regions li").first.wait_for(timeout=TIMEOUT_MS)
        regions = page.page.locator("#regions li").all_inner_texts()
        assert regions and all("score" in r for r in regions)
        changed = lambda img: np.abs(img.astype(np.int16) - plain.astype(np.int16)).mean() > 5  # noqa: E731
        assert changed(page.canvas_until("query", changed)), "the query did not recolour the splats"
        page.page.click("#query-clear")
        page.wait("s.coloured === null")
        assert not changed(page.canvas_until("cleared", lambda img: not changed(img)))
        assert page.page.locator("#regions li").count() == 0
        assert page.errors == [], page.errors
        page.page.close()


def test_api_keys_and_a_clear_message_on_a_wrong_key(browser, tmp_path, redkitchen_dir):
    with ServiceThread(settings(tmp_path, api_keys=["viewer-key"])) as svc, \
            Client(svc.grpc_target, svc.http_url, api_key="viewer-key") as c:
        sid = c.create_session(name="keyed").id
        stream(c, sid, iter_dataset(redkitchen_dir, limit=4), 4)
        page = Page(browser, svc.http_url)
        msg = page.page.locator("#auth-msg")
        msg.wait_for(state="visible", timeout=TIMEOUT_MS)
        assert "needs an API key" in msg.inner_text()
        page.page.fill("#api-key", "not-the-key")
        page.page.click("#save-key")
        page.page.wait_for_function(
            "document.getElementById('auth-msg').textContent.includes('refused')", timeout=TIMEOUT_MS)
        assert "401" in msg.inner_text()
        assert page.page.locator(f"tr[data-sid='{sid}']").count() == 0
        page.canvas("wrong-key")  # saved for a person to look at
        page.page.fill("#api-key", "viewer-key")
        page.page.click("#save-key")
        page.page.locator(f"tr[data-sid='{sid}']").wait_for(timeout=TIMEOUT_MS)
        page.wait("s.loaded && s.loaded.count > 0")  # the only session: selected by itself
        assert msg.is_hidden()
        assert page.page.evaluate("sessionStorage.getItem('embodiedsplat.apiKey')") == "viewer-key"
        assert_drawn(page.canvas_until("with-key", is_drawn))
        # the only console errors: the browser's own lines for the refused requests
        assert all("401" in e for e in page.errors), page.errors
        page.page.close()


# ------------------------------------------------------------------ a labelled synthetic scene
SYN_D = 64  # class vectors in 64-D: two random unit vectors have cosine ~N(0, 1/8), far below the threshold
MIN_SCORE = 0.6


def class_vectors(n: int) -> np.ndarray:
    v = np.random.default_rng(11).normal(size=(n, SYN_D))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def labelled_frames(root: Path, vectors: np.ndarray):
    """The synthetic scene's frames with perception supplied from its ground truth: one instance per
    labelled object in view, with the vector of its class."""
    from embodiedsplat_client import pb

    from embodiedsplat.datasets import ScanNetDataset

    ds = ScanNetDataset(root)
    for f in iter_dataset(root):
        sem, ins = ds.labels(int(f.seq))
        keys = np.unique(ins[ins > 0])
        ids = np.full(ins.shape, -1, np.int32)
        feats = np.zeros((len(keys), SYN_D), np.float32)
        for k, key in enumerate(keys):
            m = ins == key
            ids[m] = k
            feats[k] = vectors[np.bincount(sem[m]).argmax()]
        f.perception.CopyFrom(pb.SuppliedPerception(instance_ids=ids.tobytes(), features=feats.tobytes(),
                                                    num_instances=len(keys), dim=SYN_D, embedding_space="syn"))
        yield f


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def test_a_query_colours_the_pixels_of_the_queried_object(server, browser, tmp_path):
    """From a known camera (the last keyframe's view), the pixels a query for a class in the scene colours
    overlap that class's ground-truth mask (ray-cast from the same camera); an absent class colours none."""
    from embodiedsplat.frame import Intrinsics
    from embodiedsplat.synthetic import SceneSpec, generate_scene
    from embodiedsplat.synthetic.render import render_view
    from embodiedsplat.synthetic.scene import CLASSES

    gs = generate_scene(tmp_path / "synth", SceneSpec(seed=5, n_frames=10, width=160, height=120, fx=144, fy=144))
    n_classes = int(max(gs.scene.classes.max(), 1)) + 8
    vectors = class_vectors(n_classes)
    with Client(server.grpc_target, server.http_url) as c:
        s = c.create_session(name="synthetic")
        result = s.stream(labelled_frames(gs.root, vectors), total=10)
        assert not result.rejected
        m = result.acks[-1].num_gaussians
        last_key = max(a.seq for a in result.acks if a.keyframe)
    page = Page(browser, server.http_url, s.id)
    page.wait(f"s.loaded && s.loaded.count === {m} && s.keyframes.length > 0")
    page.page.uncheck("#show-cameras")  # frustum lines are not splats
    page.page.click("#last-keyframe")
    page.canvas_until("synthetic-map", is_drawn)
    cam = page.page.evaluate("window.viewer.camera()")
    W, H = cam["width"], cam["height"]

    # the ground truth from the page's camera: same pose, same vertical field of view, square pixels
    f = H / 2 / np.tan(np.radians(cam["fov"]) / 2)
    r = render_view(gs.scene, gs.poses[last_key], Intrinsics(f, f, W / 2 - 0.5, H / 2 - 0.5), W, H)
    box = r.box.numpy()
    cls = np.where(box >= 0, gs.scene.classes[np.clip(box, 0, None)], 0)
    areas = np.bincount(cls.ravel(), minlength=n_classes) / cls.size
    objects = [k for k in CLASSES if k < n_classes and CLASSES[k] not in ("wall", "floor", "ceiling")]
    present = max(objects, key=lambda k: areas[k])  # the object with the most pixels in this view
    assert areas[present] > 0.03, areas
    absent = next(k for k in range(n_classes - 1, 0, -1) if k not in set(gs.scene.classes.tolist()))

    def lit(img: np.ndarray) -> np.ndarray:
        rgb = img.astype(np.int16)
        return (rgb.max(-1) - rgb.min(-1)) > 40  # Turbo colours; the Gaussians below the threshold are grey

    def query(k: int, name: str, ok) -> np.ndarray:
        page.page.fill("#query-threshold", str(MIN_SCORE))
        page.page.fill("#query-text", str(vectors[k].tolist()))
        done = page.state("s.loads")
        page.page.click("#query-form button[type=submit]")
        page.wait(f"s.query && s.colouredFor === s.query && s.coloured === s.loaded.revision && s.loads === {done}")
        # Spark draws a new mesh once its worker sorted it: the canvas, once it shows what is asserted (or 30 s)
        return lit(page.canvas_until(name, lambda img: ok(lit(img))))

    truth = cls == present
    shown = query(present, "synthetic-present", lambda m: iou(m, truth) > 0.5)
    score = iou(shown, truth)
    print(f"viewer mask IoU for {CLASSES[present]}: {score:.3f} (lit {shown.mean():.1%}, truth {truth.mean():.1%})")
    assert score > 0.5, score
    # a wrong camera (or colours on the wrong splats) would not overlap: the same mask shifted by a tenth
    assert iou(shown, np.roll(truth, W // 10, axis=1)) < score - 0.1
    none = query(absent, "synthetic-absent", lambda m: m.mean() < 0.002)
    assert none.mean() < 0.002, none.mean()
    assert (none & truth).sum() < 0.01 * truth.sum()

    # class list mode: every class in view (the queried one first: the page's first class colour), coloured
    # by its segment label, with a legend
    in_view = [k for k in np.argsort(-areas) if areas[k] > 0 and k not in (0, present)]
    listed = [present] + in_view[:16]
    assert sum(areas[listed]) > 0.99, "a class in view is not listed"
    page.page.fill("#classes-text", str([vectors[k].tolist() for k in listed]))
    page.page.click("#classes-form button[type=submit]")
    page.wait("s.query && s.query.labels && s.colouredFor === s.query && s.coloured === s.loaded.revision")
    # CLASS_COLOURS of viewer.js (the first ones), the page's background and its grey for "unlabelled"
    palette = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                        [140, 86, 75], [227, 119, 194], [188, 189, 34], [23, 190, 207], [255, 187, 120],
                        [152, 223, 138], [255, 152, 150], [197, 176, 213], [196, 156, 148], [247, 182, 210],
                        [219, 219, 141], [158, 218, 229]][:len(listed)] + [[0x15, 0x17, 0x1A], [90, 90, 90]], np.float64)

    def first_class(img: np.ndarray) -> np.ndarray:
        """Pixels whose nearest page colour (splat shading darkens them) is that of the first class."""
        d = np.linalg.norm(img.astype(np.float64)[:, :, None] - palette, axis=-1)
        return d.argmin(-1) == 0

    shown = first_class(page.canvas_until("synthetic-classes", lambda img: iou(first_class(img), truth) > 0.5))
    print(f"viewer class-mode mask IoU for {CLASSES[present]}: {iou(shown, truth):.3f}")
    assert iou(shown, truth) > 0.5
    assert page.page.locator("#legend li").count() == len(listed)
    # click a splat in the middle of the object: the panel names its class
    inner = truth.copy()
    for axis in (0, 1):
        for d in (-10, 10):
            inner &= np.roll(truth, d, axis=axis)  # 10 pixels inside the object's mask
    v, u = np.argwhere(inner)[len(np.argwhere(inner)) // 2]
    at = page.page.locator("#canvas").bounding_box()
    page.page.mouse.click(at["x"] + u + 0.5, at["y"] + v + 0.5)
    pick = page.page.locator("#pick")
    pick.wait_for(state="visible", timeout=TIMEOUT_MS)
    assert "class 0 " in pick.inner_text(), pick.inner_text()  # the vectors' names: their list positions
    # ... and its top classes, ranked by probability: the queried class first
    page.page.locator("#pick-classes li").first.wait_for(timeout=TIMEOUT_MS)
    page.wait("s.pickedClasses !== null")
    top = page.state("s.pickedClasses")["top"]
    items = page.page.locator("#pick-classes li").all_inner_texts()
    print(f"viewer click on the {CLASSES[present]}: top classes {items}")
    assert len(items) == len(top) == min(5, len(listed)) and top[0]["class_index"] == 0, (items, top)
    probs = [t["prob"] for t in top]
    assert probs == sorted(probs, reverse=True) and probs[0] > probs[-1]
    assert items[0].startswith("0 · ") and items[1].split(" · ")[0] != "0"
    assert page.errors == [], page.errors
    page.page.close()


def test_live_updates_fetch_only_the_changed_gaussians(server, browser, tmp_path):
    """While frames stream in, the page patches its map with the records new or changed since its revision
    (a delta much smaller than the map), checks the result against the server's CRC, and draws it."""
    from embodiedsplat.synthetic import SceneSpec, generate_scene

    n = 16
    gs = generate_scene(tmp_path / "synth", SceneSpec(seed=2, n_frames=n, width=160, height=120, fx=144, fy=144))
    frames = list(labelled_frames(gs.root, class_vectors(64)))
    with Client(server.grpc_target, server.http_url) as c:
        s = c.create_session(name="synthetic-live")
        result = s.stream(frames[:n - 2], total=n - 2)
        assert not result.rejected
        page = Page(browser, server.http_url, s.id)
        page.wait(f"s.loaded && s.loaded.count === {result.acks[-1].num_gaussians}")
        # the first load is a full one; the page may already have patched a delta on top of it (a keyframe's
        # map revision can reach the view after its ack), which is what the rest of the test checks anyway
        assert page.state("s.loads") >= 1 and page.state("s.lastUpdate.kind") in ("full", "delta")
        page.page.evaluate("window.__sameDocument = true")
        result = s.stream(frames[n - 2:], total=2)
        assert not result.rejected and any(a.keyframe for a in result.acks)
        m = result.acks[-1].num_gaussians
        page.wait(f"s.loaded && s.loaded.count === {m}")
    u = page.state("s.lastUpdate")
    print(f"viewer live update: {u}, full map {16 * m} bytes ({32 * m} as .splat)")
    assert u["kind"] == "delta" and u["crc_ok"] is True, u
    assert 0 < u["changed"] < m and u["bytes"] == 4 + 20 * u["changed"]
    assert u["bytes"] < 0.5 * 16 * m, (u, m)  # much less than the whole map
    assert page.page.evaluate("window.__sameDocument === true")
    assert_drawn(page.canvas_until("synthetic-live-delta", is_drawn))
    # the splats patched in the page are those Spark reads from the whole map
    words = "window.viewer.packedWords()"
    patched = np.array(page.page.evaluate(words), np.uint32).view(np.uint8).reshape(-1, 16)
    loads = page.state("s.loads")
    page.page.evaluate("window.viewer.reloadWhole()")
    page.wait(f"s.loads > {loads} && s.lastUpdate.kind === 'full'")
    whole = np.array(page.page.evaluate(words), np.uint32).view(np.uint8).reshape(-1, 16)
    assert patched.shape == whole.shape == (m, 16)
    np.testing.assert_array_equal(patched, whole)  # byte for byte
    # and what the page hands Spark is what Spark itself makes of the .splat export (its former load path)
    words = np.array(page.page.evaluate(f"window.viewer.loadSplatFile('/v1/sessions/{s.id}/splat', "
                                        "{words: true}).then((r) => r.words)"), np.uint32).reshape(-1, 4)
    assert_same_splats(patched.view(np.uint32), np.array(page.page.evaluate("window.viewer.origin()")),
                       words, server.manager.get(s.id).mapper.gaussians())
    assert page.errors == [] and page.state("s.errors") == [], (page.errors, page.state("s.errors"))
    page.page.close()


def assert_same_splats(ours: np.ndarray, origin: np.ndarray, spark: np.ndarray, g) -> None:
    """The page's packed splats (store order, centres from ``origin``) vs Spark's packing of the .splat
    records of the same map (importance order, absolute centres), each within the rounding of both."""
    from embodiedsplat.io.packed_splat import MAX_ROTATION_ERROR_DEG, packed_to_arrays
    from embodiedsplat.io.ply import view_arrays
    from embodiedsplat.io.splat import splat_order

    a = view_arrays(g)
    ours = ours[splat_order(a["opacities"], a["scales"])]  # record k of .splat = Gaussian order[k]
    assert ours.shape == spark.shape
    np.testing.assert_array_equal(ours[:, 0], spark[:, 0])  # r, g, b, alpha bytes
    mine, theirs = packed_to_arrays(ours, origin), packed_to_arrays(spark, np.zeros(3))
    x = a["means"][splat_order(a["opacities"], a["scales"])].astype(np.float64)
    bound = (np.abs(x - origin) + np.abs(x)) * 2.0 ** -11 + 2.0 ** -24
    assert (np.abs(mine["means"] - theirs["means"]) <= bound).all()
    shifts = np.array([0, 8, 16], np.uint32)
    ds = ((ours[:, 3:4] >> shifts) & 255).astype(np.int16) - ((spark[:, 3:4] >> shifts) & 255).astype(np.int16)
    assert np.abs(ds).max() <= 1 and (ds != 0).mean() < 0.01  # log-scale bytes: ties of float32 vs float64
    # rotations: ours from the floats, Spark's from .splat's 8-bit quaternion: both near the float one
    dot = np.clip(np.abs((mine["quats"] * theirs["quats"]).sum(1)), 0, 1)
    rot = np.degrees(2 * np.arccos(dot))
    assert np.percentile(rot, 99) <= 2 * MAX_ROTATION_ERROR_DEG and np.median(rot) < 1.5, (np.median(rot), rot.max())
