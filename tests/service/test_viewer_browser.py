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

    def __init__(self, browser, url: str):
        self.page = browser.new_page(viewport=VIEWPORT)
        self.errors: list[str] = []
        self.page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))
        self.page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))
        self.page.goto(f"{url}/viewer")

    def state(self, expr: str):
        return self.page.evaluate(f"(() => {{ const s = window.viewerState; return {expr}; }})()")

    def wait(self, expr: str, timeout: int = TIMEOUT_MS) -> None:
        self.page.wait_for_function(f"(() => {{ const s = window.viewerState; return {expr}; }})()", timeout=timeout)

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

    def canvas_until(self, name: str, ok, timeout_s: float = 30.0) -> np.ndarray:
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
