"""End-to-end mapping speed with the default perception: 7-Scenes frames at 512x384 through ``OnlineMapper``.

Each frame is read from disk, decoded and resized (timed apart), then ``add_frame`` runs the shipped
default perception (``conse``) and fusion. Reports the first keyframe (kernel-cache loads, ONNX Runtime
session creation), the median steady keyframe (from the 4th on) with its perception share, and
keyframes/s with and without the decode. Issue 14: end-to-end mapping keeps >= 5 keyframes/s.

Usage: ``python bench/end_to_end.py [--threads 1] [--step 10] [--json PATH]``
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_json_argument, machine_info, print_table, scene_gravity, write_json  # noqa: E402
from real_queries import resized  # noqa: E402

from embodiedsplat import MapConfig, OnlineMapper  # noqa: E402
from embodiedsplat.datasets import SevenScenesDataset, default_data_root  # noqa: E402
from embodiedsplat.perception import create_perception  # noqa: E402


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data_root() / "7scenes-redkitchen")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (perception)")
    ap.add_argument("--step", type=int, default=10, help="map every STEP-th frame of the sequence")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/embodiedsplat-conse-cache"))
    add_json_argument(ap)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    ds = SevenScenesDataset(args.data)
    gravity = scene_gravity(args.data)
    t0 = time.perf_counter()
    perception = create_perception("conse", cache_dir=str(args.cache), threads=args.threads)
    mapper = OnlineMapper(MapConfig(gravity=gravity, keyframe_distance=0.1), perception)
    create_s = time.perf_counter() - t0
    decode, keyframe, perceive = [], [], []
    for i in range(0, len(ds), args.step):
        t0 = time.perf_counter()
        frame = resized(ds[i], 512, 384)
        t1 = time.perf_counter()
        report = mapper.add_frame(frame)
        t2 = time.perf_counter()
        decode.append(t1 - t0)
        if report.keyframe:
            keyframe.append(t2 - t1)
            perceive.append(mapper.perception.last_timings["total"] / 1e3)
    steady, steady_perception = statistics.median(keyframe[3:]), statistics.median(perceive[3:])
    dec = statistics.median(decode)
    res = {
        "machine": machine_info(), "threads": args.threads, "frames": len(decode), "keyframes": len(keyframe),
        "crop_backend": getattr(getattr(perception, "extractor", None), "crop_backend", None),
        "create_s": create_s, "first_keyframe_ms": keyframe[0] * 1e3,
        "keyframe_ms_median": steady * 1e3, "perception_ms_median": steady_perception * 1e3,
        "decode_ms_median": dec * 1e3,
        "keyframes_per_s_steady": 1 / steady, "keyframes_per_s_with_decode": 1 / (steady + dec),
        "keyframes_per_s_all": len(keyframe) / sum(keyframe),
    }
    print_table([
        ("frames / keyframes", f"{res['frames']} / {res['keyframes']}"),
        ("perception created (s)", f"{create_s:.2f}"),
        ("first keyframe (ms)", f"{res['first_keyframe_ms']:.0f}"),
        ("steady keyframe, add_frame (ms)", f"{res['keyframe_ms_median']:.1f}"),
        ("  of which perception (ms)", f"{res['perception_ms_median']:.1f}"),
        ("decode + resize per frame (ms)", f"{res['decode_ms_median']:.1f}"),
        ("keyframes/s steady", f"{res['keyframes_per_s_steady']:.2f}"),
        ("keyframes/s steady, with decode", f"{res['keyframes_per_s_with_decode']:.2f}"),
        ("keyframes/s over all keyframes", f"{res['keyframes_per_s_all']:.2f}"),
    ], ["figure", "value"])
    write_json(args.json, res)
    return res


if __name__ == "__main__":
    main()
