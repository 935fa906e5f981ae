"""The /viewer page: how long a map of N Gaussians takes to reach the page over loopback.

A session holds a fixed map of N pixel splats of 7-Scenes frames (as bench/render.py makes them; no
semantics). Before / after, interleaved in one run:

- from Python: ``GET .../splat`` (32-byte ``.splat`` records: what the page read before, the same encoder
  and sort as its former ``.../splat/updates``) vs ``GET .../splat/updates`` (16-byte packed records,
  :mod:`embodiedsplat.io.packed_splat`): the server's copy under the lock, encoding, CRC and transfer;
- in headless Chromium (Debian's, SwiftShader WebGL): the page's former load path (fetch of the
  ``.splat`` records + Spark's ``.splat`` reader + ``SplatMesh``: ``window.viewer.loadSplatFile``, in a
  page with no session selected) vs the page's own load (fetch of the packed records + ``SplatMesh``,
  ``viewerState.timings``), and the wall time from opening ``/viewer/#<session>`` (bundle, session
  list, fetch, build) to the map being in the page, and to a first drawn canvas (``--no-drawn``: skip:
  software rasterisation of 1M splats takes a minute on a busy 2-core box).

Usage: ``python bench/viewer_load.py [--n 1000000] [--repeats 3] [--no-drawn] [--json PATH]``
"""

from __future__ import annotations

import argparse
import base64
import io
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_json_argument, machine_info, print_table, time_ms, write_json  # noqa: E402
from render import pixel_splats, subsample  # noqa: E402

from embodiedsplat.datasets import SevenScenesDataset, default_data_root  # noqa: E402
from embodiedsplat.mapper import GaussianView  # noqa: E402
from embodiedsplat_server.app import ServiceThread  # noqa: E402
from embodiedsplat_server.settings import Settings  # noqa: E402

CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--no-sandbox"]


@dataclass
class _Report:
    keyframe: bool = False
    timings_ms: dict = field(default_factory=dict)


class FixedMapper:
    """A map that frames do not change: N given Gaussians, no semantics (the Mapper protocol's reads)."""

    revision = 1
    feature_dim = None

    def __init__(self, means, quats, scales, opacities, colors):
        m = means.shape[0]
        self.view = GaussianView(means, scales, quats, opacities, colors, torch.ones(m),
                                 torch.zeros(m, 0, dtype=torch.int32), torch.zeros(m, 0), torch.zeros(0, 1))

    def __len__(self) -> int:
        return len(self.view)

    def add_frame(self, frame):
        return _Report()

    def gaussians(self) -> GaussianView:
        return self.view

    def query(self, text_embeddings):
        return torch.zeros(len(self))

    def classify(self, class_embeddings, return_probs=False):
        return torch.full((len(self),), -1), torch.zeros(len(self))

    def stats(self) -> dict:
        return {"num_gaussians": len(self), "codebook_size": 0}

    def state_dict(self) -> dict:
        return {}


class FixedFactory:
    perception = None

    def __init__(self, arrays):
        self.arrays = arrays

    def __call__(self) -> FixedMapper:
        return FixedMapper(*self.arrays)

    def from_state(self, state):
        return self()


def splats(n: int):
    ds = SevenScenesDataset(default_data_root() / "7scenes-redkitchen")
    frames = [ds[i] for i in range(0, len(ds), max(1, len(ds) // 40))][:40]
    return subsample(pixel_splats(frames, stride=1), n)


def canvas_std(page) -> float:
    from PIL import Image

    data = page.evaluate("document.getElementById('canvas').toDataURL('image/png')")
    return float(np.asarray(Image.open(io.BytesIO(base64.b64decode(data.split(",", 1)[1]))).convert("L")).std())


def browser_load(url: str, sid: str, n: int, repeats: int, drawn: bool) -> list[dict]:
    from playwright.sync_api import sync_playwright

    out = []
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS, headless=True)
        for _ in range(repeats):
            run = {}
            # before: the former load path, in a page that shows no session (two exist, no #fragment)
            page = b.new_page(viewport={"width": 960, "height": 600})
            page.goto(f"{url}/viewer/", timeout=120_000)
            page.wait_for_function("window.viewer && window.viewerState.sessions.length > 1", timeout=120_000)
            t = page.evaluate(f"window.viewer.loadSplatFile('/v1/sessions/{sid}/splat')")
            assert t["count"] == n, t
            run |= {"splat_fetch_ms": t["fetch_ms"], "splat_build_ms": t["build_ms"], "splat_total_ms": t["total_ms"],
                    "splat_bytes": t["bytes"]}
            page.close()
            # after: the page's own load of the session of its URL's fragment
            page = b.new_page(viewport={"width": 960, "height": 600})
            t0 = time.perf_counter()
            page.goto(f"{url}/viewer/#{sid}", wait_until="commit", timeout=120_000)
            page.wait_for_function(f"window.viewerState && window.viewerState.loaded && "
                                   f"window.viewerState.loaded.count === {n}", timeout=120_000)
            t_loaded = time.perf_counter() - t0
            timings = page.evaluate("window.viewerState.timings")
            run |= {"page_fetch_ms": timings["fetch_ms"], "page_build_ms": timings["build_ms"],
                    "page_total_ms": timings["total_ms"], "page_bytes": timings["bytes"],
                    "open_to_loaded_ms": t_loaded * 1e3,
                    # since navigation began: the bundle running, the map's fetch starting, the map built
                    "nav_to_module_ms": timings["module_ms"], "nav_to_fetch_ms": timings["start_ms"],
                    "nav_to_built_ms": timings["done_ms"]}
            if drawn:
                while canvas_std(page) <= 10 and time.perf_counter() - t0 < 240:  # first canvas with splats on it
                    page.wait_for_timeout(100)
                run["open_to_drawn_ms"] = (time.perf_counter() - t0) * 1e3
            # the former page's open -> loaded: the same page around the former fetch + build
            run["splat_open_to_loaded_ms"] = run["open_to_loaded_ms"] - run["page_total_ms"] + run["splat_total_ms"]
            out.append(run)
            page.close()
        b.close()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="Gaussians in the map")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-drawn", dest="drawn", action="store_false", help="do not wait for a drawn canvas")
    add_json_argument(ap)
    args = ap.parse_args(argv)
    arrays = splats(args.n)
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as tmp:
        st = Settings(grpc_host="127.0.0.1", grpc_port=0, http_host="127.0.0.1", http_port=0, data_dir=Path(tmp),
                      perception="supplied", log_level="warning", restore=False)
        with ServiceThread(st, mapper_factory=FixedFactory(arrays)) as svc, httpx.Client(timeout=120) as http:
            sid = http.post(f"{svc.http_url}/v1/sessions", json={"name": "bench"}).json()["session_id"]
            http.post(f"{svc.http_url}/v1/sessions", json={"name": "other"}).raise_for_status()
            svc.manager.get(sid).num_gaussians = args.n  # as after a frame: the page compares it with its map
            base = f"{svc.http_url}/v1/sessions/{sid}"
            rest = {"splat": [], "updates": []}
            for _ in range(args.repeats):  # interleaved: before, after
                for name, path in (("splat", "/splat"), ("updates", "/splat/updates")):
                    rest[name].append(time_ms(lambda p=path: http.get(base + p).raise_for_status(), 1, warmup=0))
            load.append(os.getloadavg()[0])
            runs = browser_load(svc.http_url, sid, args.n, args.repeats, args.drawn)
            load.append(os.getloadavg()[0])
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    rest_med = {k: statistics.median(r["median_ms"] for r in v) for k, v in rest.items()}
    rows = [("GET .../splat (.splat, 32 B) vs GET .../splat/updates (packed, 16 B), Python client",
             rest_med["splat"], rest_med["updates"]),
            ("page: fetch", med["splat_fetch_ms"], med["page_fetch_ms"]),
            ("page: Spark build", med["splat_build_ms"], med["page_build_ms"]),
            ("page: fetch + build", med["splat_total_ms"], med["page_total_ms"]),
            ("page: navigation -> script runs (bundle, three.js, Spark)", "-", med["nav_to_module_ms"]),
            ("page: navigation -> map fetch starts (+ session list)", "-", med["nav_to_fetch_ms"]),
            ("page: open -> map in page", med["splat_open_to_loaded_ms"], med["open_to_loaded_ms"])]
    if args.drawn:
        rows.append(("page: open -> drawn canvas (SwiftShader)", "-", med["open_to_drawn_ms"]))
    print(f"{args.n:,} Gaussians ({med['splat_bytes'] / 2**20:.1f} MiB of .splat, {med['page_bytes'] / 2**20:.1f} MiB "
          f"packed), median of {args.repeats}; 1-min load average {', '.join(f'{x:.1f}' for x in load)}")
    print_table(rows, ["step", "before ms", "after ms"])
    write_json(args.json, {"n": args.n, "rest": rest, "rest_median_ms": rest_med, "browser": runs,
                           "browser_median": med, "loadavg": load, "machine": machine_info()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
