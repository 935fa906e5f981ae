"""The /viewer page: how long a map of N Gaussians takes to reach the page over loopback.

A session holds a fixed map of N pixel splats of 7-Scenes frames (as bench/render.py makes them; no
semantics). Timed: ``GET /v1/sessions/{id}/splat`` from Python (server side: the copy under the lock, the
records, the CRC, the transfer), and in headless Chromium (Debian's, SwiftShader WebGL) the page's own
load of the map: fetch + Spark's PackedSplats / SplatMesh build (``viewerState.timings``), plus the wall
time from opening the page (``/viewer/#<session>``, bundle included) to the map being in the page, and
to a drawn canvas.

Usage: ``python bench/viewer_load.py [--n 1000000] [--repeats 3] [--json PATH]``
"""

from __future__ import annotations

import argparse
import base64
import io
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


def browser_load(url: str, sid: str, n: int, repeats: int) -> list[dict]:
    from playwright.sync_api import sync_playwright

    out = []
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS, headless=True)
        for _ in range(repeats):
            page = b.new_page(viewport={"width": 960, "height": 600})
            t0 = time.perf_counter()
            page.goto(f"{url}/viewer/#{sid}")  # the page selects the session of its URL's fragment
            page.wait_for_function(f"window.viewerState && window.viewerState.loaded && "
                                   f"window.viewerState.loaded.count === {n}", timeout=120_000)
            t_loaded = time.perf_counter() - t0
            while True:  # first canvas with splats on it
                data = page.evaluate("document.getElementById('canvas').toDataURL('image/png')")
                from PIL import Image

                img = np.asarray(Image.open(io.BytesIO(base64.b64decode(data.split(",", 1)[1]))).convert("L"))
                if img.std() > 10 or time.perf_counter() - t0 > 120:
                    break
                page.wait_for_timeout(50)
            t_drawn = time.perf_counter() - t0
            timings = page.evaluate("window.viewerState.timings")
            out.append({"page_fetch_ms": timings["fetch_ms"], "page_build_ms": timings["build_ms"],
                        "open_to_loaded_ms": t_loaded * 1e3, "open_to_drawn_ms": t_drawn * 1e3})
            page.close()
        b.close()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="Gaussians in the map")
    ap.add_argument("--repeats", type=int, default=3)
    add_json_argument(ap)
    args = ap.parse_args(argv)
    arrays = splats(args.n)
    with tempfile.TemporaryDirectory() as tmp:
        st = Settings(grpc_host="127.0.0.1", grpc_port=0, http_host="127.0.0.1", http_port=0, data_dir=Path(tmp),
                      perception="supplied", log_level="warning", restore=False)
        with ServiceThread(st, mapper_factory=FixedFactory(arrays)) as svc, httpx.Client(timeout=120) as http:
            sid = http.post(f"{svc.http_url}/v1/sessions", json={"name": "bench"}).json()["session_id"]
            svc.manager.get(sid).num_gaussians = args.n  # as after a frame: the page compares it with its map
            url = f"{svc.http_url}/v1/sessions/{sid}/splat"
            rest = time_ms(lambda: http.get(url).raise_for_status(), args.repeats)
            runs = browser_load(svc.http_url, sid, args.n, args.repeats)
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    rows = [("GET .../splat (Python client)", rest["median_ms"]),
            ("page: fetch", med["page_fetch_ms"]), ("page: Spark build", med["page_build_ms"]),
            ("page: open -> map in page", med["open_to_loaded_ms"]),
            ("page: open -> drawn canvas", med["open_to_drawn_ms"])]
    print(f"{args.n:,} Gaussians ({32 * args.n / 2**20:.1f} MiB of .splat), median of {args.repeats}")
    print_table(rows, ["step", "ms"])
    write_json(args.json, {"n": args.n, "rest_get_splat": rest, "browser": runs, "browser_median": med,
                           "machine": machine_info()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
