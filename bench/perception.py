"""Perception per-frame cost on CPU: segmenters, ConSE dense / crops features, text encoding.

Real 7-Scenes frames at 640x480 and resized to 512x384 (the issue's target resolution).
Creation (model loading, class-name embeddings) is excluded and reported separately.
Usage: ``python bench/perception.py [--frames N] [--repeats R] [--threads T] [--resolutions 512x384] [--json PATH]``.
Targets per 512x384 frame on this CPU: ``conse-dense`` segmenter + dense features <= 150 ms; the
``conse`` backend (segmenter + segment-crop features + structure prior) <= 100 ms (``conse_process_ms``,
with ``conse-dense`` in the same run as the reference).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _common import add_json_argument, machine_info, print_table, time_ms, write_json
from PIL import Image

from embodiedsplat.datasets import SevenScenesDataset, default_data_root
from embodiedsplat.frame import Frame
from embodiedsplat.perception import ColorSegmenter, GeometricSegmenter, create_perception

PROMPTS = [
    "chair", "table", "coffee mug", "cup", "book", "magazine", "television", "sink", "cupboard", "wall",
    "floor", "window", "door", "keyboard", "monitor", "bottle", "plant", "lamp", "shelf", "kettle",
]


def resized(frame: Frame, W: int, H: int) -> Frame:
    """The frame at W x H (bilinear colour, nearest depth, scaled intrinsics)."""
    if (frame.width, frame.height) == (W, H):
        return frame
    rgb = np.asarray(Image.fromarray(frame.rgb.numpy()).resize((W, H), Image.BILINEAR))
    depth = np.asarray(Image.fromarray(frame.depth.numpy()).resize((W, H), Image.NEAREST))
    K = frame.intrinsics.scaled(W / frame.width, H / frame.height)
    return Frame(rgb, depth.astype(np.float32), K, frame.pose, frame.timestamp)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data_root() / "7scenes-redkitchen")
    ap.add_argument("--frames", type=int, default=4, help="distinct frames (spread over the sequence)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per frame")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--resolutions", default="640x480,512x384", help="comma-separated WxH (512x384 is required)")
    add_json_argument(ap)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    ds = SevenScenesDataset(args.data)
    idx = np.linspace(0, len(ds) - 1, args.frames).round().astype(int)
    frames = [ds[int(i)] for i in idx]

    with tempfile.TemporaryDirectory() as cache:
        t0 = time.perf_counter()
        dense = create_perception("conse-dense", device=args.device, cache_dir=cache, threads=args.threads)
        create_dense_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        crops = create_perception("conse-crops", device=args.device, cache_dir=cache, threads=args.threads)
        create_crops_s = time.perf_counter() - t0
        default = create_perception("conse", device=args.device, cache_dir=cache, threads=args.threads)
    gpath = args.data / "gravity-direction.txt"
    if gpath.is_file():
        default.set_gravity(np.loadtxt(gpath))

    geo, geo_colour, colour = GeometricSegmenter(), GeometricSegmenter(color_refine=True), ColorSegmenter()
    results: dict = {"machine": machine_info(), "frames": [int(i) for i in idx], "repeats": args.repeats,
                     "create_conse_dense_s": create_dense_s, "create_conse_crops_cached_s": create_crops_s,
                     # what runs the conse crop classifier: "onnxruntime" where onnx + onnxruntime are installed
                     "conse_crop_backend": getattr(default.extractor, "crop_backend", "torch")}
    if args.threads:  # machine_info's numba.get_num_threads() starts numba's OpenMP pool, which sets this
        torch.set_num_threads(args.threads)  # thread's OpenMP count (shared with torch) to all cores
    results["torch_threads_timed"] = torch.get_num_threads()
    results["loadavg_start"] = os.getloadavg()
    rows = []
    sizes = [tuple(int(v) for v in r.split("x")) for r in args.resolutions.split(",") if r.strip()]
    if (512, 384) not in sizes:
        ap.error("--resolutions must include 512x384 (the headline figures)")
    for W, H in sizes:
        fr = [resized(f, W, H) for f in frames]
        ids = [geo.segment(f) for f in fr]

        best = [0.0, 0.0]

        def over_frames(fn, fr=fr, ids=ids, best=best):
            stats = [time_ms(lambda f=f, i=i: fn(f, i), args.repeats) for f, i in zip(fr, ids, strict=True)]
            wall = float(np.median([s["median_ms"] for s in stats]))
            best[0] = float(min(s["min_ms"] for s in stats))  # least-contended run (loaded machines)
            best[1] = float(np.median([s["cpu_min_ms"] for s in stats]))  # per frame the least CPU, median over frames
            return wall, float(np.median([s["cpu_median_ms"] for s in stats]))

        r = {}
        r["segment_ms"], r["segment_cpu_ms"] = over_frames(lambda f, i: geo.segment(f))
        r["segment_color_refine_ms"], _ = over_frames(lambda f, i: geo_colour.segment(f))
        r["segment_color_only_ms"], _ = over_frames(lambda f, i: colour.segment(f))
        r["features_dense_ms"], r["features_dense_cpu_ms"] = over_frames(lambda f, i: dense.extractor.extract(f, i))
        r["features_crops_ms"], _ = over_frames(lambda f, i: crops.extractor.extract(f, i))
        r["process_dense_ms"], _ = over_frames(lambda f, i: dense.process(f))
        r["process_dense_min_ms"] = best[0]
        r["conse_process_ms"], r["conse_process_cpu_ms"] = over_frames(lambda f, i: default.process(f))
        r["conse_process_min_ms"], r["conse_process_cpu_min_ms"] = best
        r["conse_structure_ms"], r["conse_structure_cpu_ms"] = over_frames(
            lambda f, i: default.extractor.structure.label(f, i))
        # the worktop / sink split (needs base-unit fronts seen before: every frame has been labelled above)
        r["conse_split_ms"], r["conse_split_cpu_ms"] = over_frames(lambda f, i: default.extractor.structure.split(f, i))
        r["conse_fronts_known"] = len(default.extractor.structure._fronts)
        r["text_20_prompts_ms"] = time_ms(lambda: dense.encode_text(PROMPTS), args.repeats)["median_ms"]
        r["segments_median"] = float(np.median([int(i.max()) + 1 for i in ids]))
        r["segment_plus_dense_ms"] = r["segment_ms"] + r["features_dense_ms"]
        results[f"{W}x{H}"] = r
        rows.append([f"{W}x{H}", r["segment_ms"], r["features_dense_ms"], r["features_crops_ms"],
                     r["segment_plus_dense_ms"], r["process_dense_ms"], r["conse_process_ms"],
                     r["conse_structure_ms"], r["text_20_prompts_ms"],
                     r["segment_color_refine_ms"], r["segment_color_only_ms"], r["segments_median"]])
    results["loadavg_end"] = os.getloadavg()
    results["torch_threads_end"] = torch.get_num_threads()
    # the headline keys: the 512x384 figures
    for k in ("segment_ms", "features_dense_ms", "features_crops_ms", "text_20_prompts_ms", "segment_plus_dense_ms"):
        results[k] = results["512x384"][k]
    results["process_dense_min_ms"] = results["512x384"]["process_dense_min_ms"]
    for k in ("conse_process_ms", "conse_process_cpu_ms", "conse_process_min_ms", "conse_process_cpu_min_ms",
              "conse_structure_ms", "conse_structure_cpu_ms", "conse_split_ms", "conse_split_cpu_ms"):
        results[k] = results["512x384"][k]
    results["conse_target_ms"] = 100.0
    results["conse_meets_target"] = results["conse_process_ms"] <= 100.0
    results["target_ms"] = 150.0
    results["meets_target"] = results["segment_plus_dense_ms"] <= 150.0
    results["meets_target_best_run"] = results["process_dense_min_ms"] <= 150.0
    print_table(rows, ["res", "segment", "dense", "crops", "seg+dense", "process", "conse", "structure", "text20",
                       "seg+colour",
                       "colour-only", "segments"])
    print(f"512x384 segment + dense features: median {results['segment_plus_dense_ms']:.1f} ms, "
          f"best run of process() {results['process_dense_min_ms']:.1f} ms (target 150 ms)")
    print(f"512x384 conse (segment + segment crops + structure prior): median {results['conse_process_ms']:.1f} ms, "
          f"best run {results['conse_process_min_ms']:.1f} ms (target 100 ms)")
    print(f"512x384 conse process CPU time: median {results['conse_process_cpu_ms']:.1f} ms, least per frame "
          f"{results['conse_process_cpu_min_ms']:.1f} ms (structure {results['conse_structure_cpu_ms']:.1f}, split "
          f"{results['conse_split_cpu_ms']:.1f}); load average {results['loadavg_start'][0]:.1f} -> "
          f"{results['loadavg_end'][0]:.1f}")
    print(f"machine: {results['machine']}  (median ms; a loaded machine inflates wall time)")
    write_json(args.json, results)


if __name__ == "__main__":
    main()
