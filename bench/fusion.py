"""Fusion throughput: the 7-Scenes stream through OnlineMapper, perception excluded.

Each frame gets synthetic instance ids (80x80 px blocks) and random unit features, so the codebook
and Algorithm 1 run as they would with real perception. Only ``add_frame`` is timed (JPEG/PNG
decoding is excluded); ``keyframes_per_cpu_s`` divides by the process's CPU time (all threads) instead
of wall time, ``keyframes_per_main_cpu_s_warm`` by the calling thread's alone (``OnlineMapper(threads=2)``
puts part of a keyframe on a second thread: the critical path where a second core is free); the
``*_warm`` figures leave out the first two keyframes (process warm-up).
Usage: ``python bench/fusion.py [--frames N] [--backend auto|numba|torch] [--mapper-threads 1|2]
[--codebook-dtype int11 --semantic-weight-dtype uint8] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import torch

from embodiedsplat import MapConfig, OnlineMapper
from embodiedsplat.datasets import SevenScenesDataset, default_data_root


WARMUP = 2
"""Keyframes left out of the ``*_warm`` figures: the first pays numba's cache loads and first calls,
the second the first pairing and fusion calls."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data_root() / "7scenes-redkitchen")
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--dim", type=int, default=512, help="feature dimension D of the synthetic features")
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backend", default="auto", choices=("auto", "numba", "torch"),
                    help="backend of the ingest stages (embodiedsplat.backends; auto = numba on CPU)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (default 1: per-frame tensors are ~100K elements, where extra "
                         "OpenMP threads gain little and spin badly on a loaded machine)")
    ap.add_argument("--mapper-threads", type=int, default=None, choices=(1, 2),
                    help="OnlineMapper(threads=): 2 lets a keyframe use a second thread, 1 does not (default: the "
                         "engine's auto, 2 for keyframes that find the load average below the CPU count)")
    ap.add_argument("--codebook-dtype", default="float32", help="MapConfig.codebook_dtype (int11: the compact layout)")
    ap.add_argument("--semantic-weight-dtype", default="float32",
                    help="MapConfig.semantic_weight_dtype (uint8: the compact layout)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    ds = SevenScenesDataset(args.data)
    mapper = OnlineMapper(MapConfig(device=args.device, stride=args.stride, codebook_dtype=args.codebook_dtype,
                                    semantic_weight_dtype=args.semantic_weight_dtype), backend=args.backend,
                          threads=args.mapper_threads)
    gen = torch.Generator().manual_seed(0)
    busy = key_busy = key_cpu = 0.0
    warm_busy = warm_cpu = warm_main = 0.0  # keyframes after the first WARMUP (numba cache loads, first calls)
    n_key = two_threads = 0
    load_start = os.getloadavg()[0]
    stages: dict[str, float] = {}
    warm_stages: dict[str, float] = {}
    n = min(args.frames, len(ds))
    for i in range(n):
        frame = ds[i]
        ids = (torch.arange(frame.height)[:, None] // 80) * 8 + torch.arange(frame.width)[None, :] // 80
        frame = frame.with_perception(ids, torch.randn(int(ids.max()) + 1, args.dim, generator=gen), "synthetic")
        two = mapper._two_threads()   # what add_frame will choose (threads=None: by the load average)
        t, c, m = time.perf_counter(), time.process_time(), time.thread_time()
        report = mapper.add_frame(frame)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        dt, dc, dm = time.perf_counter() - t, time.process_time() - c, time.thread_time() - m
        busy += dt
        if report.keyframe:
            key_busy += dt
            key_cpu += dc
            n_key += 1
            two_threads += two
            if n_key > WARMUP:
                warm_busy += dt
                warm_cpu += dc
                warm_main += dm
                for k, v in report.timings_ms.items():
                    warm_stages[k] = warm_stages.get(k, 0.0) + v
            for k, v in report.timings_ms.items():
                stages[k] = stages.get(k, 0.0) + v
    st = mapper.stats()
    kf = st["keyframes"]
    result = {
        "frames": n,
        "codebook_dtype": args.codebook_dtype, "semantic_weight_dtype": args.semantic_weight_dtype,
        "keyframes": kf,
        "gaussians": st["num_gaussians"],
        "codebook_size": st["codebook_size"],
        "keyframes_per_s": kf / key_busy if key_busy else None,
        # per CPU-second of the whole process (all threads): the figure that a loaded machine distorts least
        "keyframes_per_cpu_s": kf / key_cpu if key_cpu else None,
        # steady state: without the first WARMUP keyframes (the first pays ~1-2 s of numba cache
        # loading and first calls, which the all-keyframe figures above spread over only ~84 keyframes)
        "keyframes_per_s_warm": (kf - WARMUP) / warm_busy if warm_busy else None,
        "keyframes_per_cpu_s_warm": (kf - WARMUP) / warm_cpu if warm_cpu else None,
        # per CPU-second of the calling thread alone: the critical path where the second core is free
        "keyframes_per_main_cpu_s_warm": (kf - WARMUP) / warm_main if warm_main else None,
        "warmup_keyframes": WARMUP,
        "frames_per_s": n / busy,
        "ms_per_keyframe": {k: v / max(kf, 1) for k, v in stages.items()},
        # wall ms per stage without the first WARMUP keyframes (the first pays the numba cache loads)
        "ms_per_keyframe_warm": {k: v / max(kf - WARMUP, 1) for k, v in warm_stages.items()},
        "semantic_mb": st["memory"]["semantic_bytes"] / 1e6,
        "geometry_mb": st["memory"]["geometry_bytes"] / 1e6,
        "stride": args.stride,
        "device": args.device,
        "backend": args.backend,
        "torch_threads": torch.get_num_threads(),
        "mapper_threads": "auto" if mapper.threads is None else mapper.threads,
        # keyframes that could use the second thread (threads=None: those that found the load average
        # below the CPU count; a map of < 16,384 Gaussians stays on one thread anyway)
        "keyframes_two_threads": two_threads,
        "load_average_start": load_start,
        "load_average_end": os.getloadavg()[0],
        "machine": platform.processor() or platform.machine(),
    }
    print(f"{'metric':<28}{'value':>14}")
    for k in ("frames", "keyframes", "gaussians", "codebook_size", "keyframes_per_s", "keyframes_per_cpu_s",
              "keyframes_per_s_warm", "keyframes_per_cpu_s_warm", "keyframes_per_main_cpu_s_warm", "frames_per_s",
              "semantic_mb", "mapper_threads", "keyframes_two_threads", "load_average_start", "load_average_end"):
        v = result[k]
        print(f"{k:<28}{v:>14.2f}" if isinstance(v, float) else f"{k:<28}{v:>14}")
    for k, v in result["ms_per_keyframe"].items():
        print(f"{'ms/keyframe ' + k:<28}{v:>14.2f}")
    for k, v in result["ms_per_keyframe_warm"].items():
        print(f"{'ms/keyframe warm ' + k:<28}{v:>14.2f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
