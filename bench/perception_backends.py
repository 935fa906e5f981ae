"""The ``conse`` default with its crop classifier on torch and on ONNX Runtime, interleaved, one thread.

Two ``conse`` perceptions that differ only in ``crop_backend`` ("torch", "onnxruntime") process the same
512x384 7-Scenes frames in turn (``--rounds`` rounds over frames 0, 333, 666, 999; the order alternates
per round), so the machine's load falls on both alike. Reports per backend the median / min process CPU
and wall ms, the creation time (on onnxruntime: with importing onnx and building the graph) and the first
``process`` call's wall time (on onnxruntime: with making the session),
and how far the features of the two are apart on ``--check-frames`` kitchen frames (per-segment cosine,
min / median, fresh perceptions fed the frames in order). Needs ``onnx`` and ``onnxruntime``.

Usage: ``python bench/perception_backends.py [--rounds 3] [--check-frames 25] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import torch
from _common import add_json_argument, machine_info, scene_gravity, write_json
from perception import resized

from embodiedsplat.datasets import SevenScenesDataset, default_data_root
from embodiedsplat.perception import create_perception


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data_root() / "7scenes-redkitchen")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--check-frames", type=int, default=25, help="frames 0, 40, 80, ... compared feature by feature")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/embodiedsplat-conse-cache"))
    add_json_argument(ap)
    args = ap.parse_args()
    torch.set_num_threads(1)
    info = machine_info()
    ds = SevenScenesDataset(args.data)
    gravity = scene_gravity(args.data)
    names = ("torch", "onnxruntime")
    p, create_s = {}, {}
    for b in names:  # creation: models, class embeddings (disk cache), and on onnxruntime the graph
        t = time.perf_counter()
        p[b] = create_perception("conse", cache_dir=str(args.cache), gravity=gravity, threads=1, crop_backend=b)
        create_s[b] = time.perf_counter() - t
    frames = [resized(ds[i], 512, 384) for i in (0, 333, 666, 999)]
    cold = {}
    for b in names:
        t = time.perf_counter()
        p[b].process(frames[0])
        cold[b] = (time.perf_counter() - t) * 1e3
    for f in frames[1:]:  # warm-up; the structure priors learn the floor and the fronts alike
        for b in names:
            p[b].process(f)
    cpu: dict[str, list[float]] = {b: [] for b in names}
    wall: dict[str, list[float]] = {b: [] for b in names}
    load0 = os.getloadavg()[0]
    for r in range(args.rounds):
        for f in frames:
            for b in names if r % 2 == 0 else names[::-1]:
                c, w = time.process_time(), time.perf_counter()
                p[b].process(f)
                cpu[b].append((time.process_time() - c) * 1e3)
                wall[b].append((time.perf_counter() - w) * 1e3)
    load1 = os.getloadavg()[0]
    cos: list[float] = []
    same_ids = True
    check = [resized(ds[i], 512, 384) for i in range(0, len(ds), 40)[: args.check_frames]]
    q = {b: create_perception("conse", cache_dir=str(args.cache), gravity=gravity, threads=1, crop_backend=b)
         for b in names}
    for f in check:  # fresh perceptions, the frames in order: both priors see the same history
        out = {b: q[b].process(f) for b in names}
        same_ids &= bool(torch.equal(out["torch"].instance_ids, out["onnxruntime"].instance_ids))
        cos += torch.nn.functional.cosine_similarity(out["torch"].instance_features,
                                                     out["onnxruntime"].instance_features).tolist()
    res = {
        **info,
        "load": [round(load0, 2), round(load1, 2)],
        "torch_threads_end": torch.get_num_threads(),
        "create_s": {b: round(create_s[b], 2) for b in names},
        "first_process_wall_ms": {b: round(cold[b], 1) for b in names},
        "process_cpu_median_ms": {b: round(statistics.median(cpu[b]), 1) for b in names},
        "process_cpu_min_ms": {b: round(min(cpu[b]), 1) for b in names},
        "process_wall_median_ms": {b: round(statistics.median(wall[b]), 1) for b in names},
        "cpu_ratio_onnxruntime_over_torch": round(
            statistics.median(cpu["onnxruntime"]) / statistics.median(cpu["torch"]), 3),
        "feature_cosine_min": round(min(cos), 6),
        "feature_cosine_median": round(statistics.median(cos), 6),
        "features_compared": len(cos),
        "instance_ids_identical": same_ids,
    }
    for k in ("first_process_wall_ms", "process_cpu_median_ms", "process_cpu_min_ms", "process_wall_median_ms"):
        print(f"{k:24s} " + "  ".join(f"{b} {res[k][b]:8.1f}" for b in names))
    print("create_s                 " + "  ".join(f"{b} {res['create_s'][b]:8.2f}" for b in names))
    print(f"CPU ratio onnxruntime / torch {res['cpu_ratio_onnxruntime_over_torch']:.3f}; feature cosine min "
          f"{res['feature_cosine_min']:.6f} median {res['feature_cosine_median']:.6f} over {len(cos)} segments of "
          f"{len(check)} frames (ids identical: {same_ids}); load {load0:.1f} -> {load1:.1f}")
    if args.json:
        write_json(args.json, res)


if __name__ == "__main__":
    main()
