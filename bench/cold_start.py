"""Cold start: time from process start to ready, and the first requests after ready vs the tenth.

    python bench/cold_start.py --json bench-cold-start.json [--frames 20] [--perception supplied]

Each row is one ``python -m embodiedsplat_server`` process on free loopback ports:

- ``ready_s``: from starting the process to the first ``/readyz`` 200 (polled every 50 ms).
- then, as a new user's first minute: one 7-Scenes frame (``first_frame_ms``: the ack's server
  processing time; a session's first frame is a keyframe) and ``--frames`` - 1 more
  (``later_keyframe_ms_median``: their keyframes; quadrant supplied perception, as bench/service.py),
  ten queries (one embedding, top_k 10, 3 boxes: ``query_1_ms`` / ``query_10_ms`` client-side
  latency) and ten 640x480 renders at a keyframe pose, RGB then heatmap (``render_1_ms`` ...).

Configurations: the kernel cache empty (``cold``, a fresh ``--cache-dir``) or filled by the row
before (``warm``), with the start-up warm-up on or off (``--no-warm-up``: the stall the warm-up
removes lands on the first requests instead).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
from _common import add_json_argument, machine_info, print_table, write_json
from embodiedsplat_client import Client
from service import ServerProcess, _frames, _settings, _with_perception, frame_source

DIM = 16


class TimedServer(ServerProcess):
    """ServerProcess that records the seconds from start to the first /readyz 200."""

    ready_s = float("nan")

    def _wait_ready(self) -> bool:
        t0 = time.perf_counter()  # the process was started just before (Popen returned)
        deadline = t0 + self.start_timeout_s
        while time.perf_counter() < deadline:
            if self.proc.poll() is not None:
                return False
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(self.http_url + "/readyz", timeout=2).status_code == 200:
                    self.ready_s = time.perf_counter() - t0
                    return True
            time.sleep(0.05)
        return False


def first_minute(svc, frames) -> dict:
    """A new user's first requests on a freshly ready server (client-side wall times, ms)."""
    out: dict = {}
    with Client(svc.grpc_target, svc.http_url, timeout=900) as c:   # a cold first query can take minutes
        s = c.create_session()
        first = s.stream(frames[:1])                 # a session's first frame is always a keyframe
        out["first_frame_ms"] = round(first.acks[0].processing_ms, 1)
        rest = s.stream(frames[1:])
        later = [a.processing_ms for a in rest.acks if a.keyframe]
        out["later_keyframe_ms_median"] = round(float(np.median(later)), 1) if later else float("nan")
        e = np.eye(DIM, dtype=np.float32)
        lat = []
        for i in range(10):
            t = time.perf_counter()
            s.query(embedding=e[i % 4], top_k=10, boxes=3)
            lat.append((time.perf_counter() - t) * 1e3)
        out |= {"query_1_ms": round(lat[0], 1), "query_10_ms": round(lat[9], 1),
                "query_2_10_median_ms": round(float(np.median(lat[1:])), 1)}
        pose = np.asarray(frames[len(frames) // 2].pose, dtype=np.float64).reshape(4, 4)
        K = (585.0, 585.0, 320.0, 240.0)
        for mode, extra in (("rgb", {}), ("heatmap", {"embedding": e[1]})):
            lat = []
            for _ in range(10):
                t = time.perf_counter()
                s.render(pose, K, 640, 480, mode, **extra)
                lat.append((time.perf_counter() - t) * 1e3)
            out |= {f"render_{mode}_1_ms": round(lat[0], 1), f"render_{mode}_10_ms": round(lat[9], 1)}
    return out


def run(cache_dir: Path, warm_up: bool, frames, perception: str) -> dict:
    with tempfile.TemporaryDirectory() as data:
        settings = _settings(data, cache_dir=cache_dir, warm_up=warm_up, perception=perception)
        with TimedServer(settings, start_timeout_s=900) as svc:
            return {"ready_s": round(svc.ready_s, 2)} | first_minute(svc, frames)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--perception", default="supplied", help="the server's --perception (frames carry "
                   "supplied perception either way)")
    add_json_argument(p)
    args = p.parse_args(argv)
    frames = _with_perception(_frames(args.frames), dim=DIM)
    rows = []
    load = machine_info().get("loadavg_1min")
    with tempfile.TemporaryDirectory() as root:
        root = Path(root)
        for name, cache, warm_up in (("cold cache, warm-up", "a", True), ("warm cache, warm-up", "a", True),
                                     ("cold cache, no warm-up", "b", False), ("warm cache, no warm-up", "b", False)):
            print(f"... {name}", file=sys.stderr, flush=True)
            rows.append({"config": name, "warm_up": warm_up} | run(root / cache, warm_up, frames, args.perception))
    keys = [k for k in rows[0] if k not in ("config", "warm_up")]
    print_table([[r["config"]] + [r[k] for k in keys] for r in rows], ["config"] + keys)
    if args.json:
        write_json(args.json, {"machine": machine_info(), "loadavg_1min_at_start": load, "frames": frame_source(),
                               "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
