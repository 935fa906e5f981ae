"""Dump the default ``conse`` perception's ids and features on 7-Scenes kitchen frames (512x384, one torch
thread, the frames in order so the structure prior learns online), to compare two versions of the engine.

Run it from each tree and compare the two files, e.g.
``PYTHONPATH=/tmp/old/src python bench/perception_same_output.py --out /tmp/old.npz`` then
``PYTHONPATH=src python bench/perception_same_output.py --out /tmp/new.npz --compare /tmp/old.npz``:
prints one JSON line (frames, identical ids, the largest feature difference, the least per-segment cosine).
Usage: ``python bench/perception_same_output.py --out F [--compare G] [--step 40] [--count 25]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from _common import scene_gravity
from perception import resized

from embodiedsplat.datasets import SevenScenesDataset, default_data_root
from embodiedsplat.perception import create_perception


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data_root() / "7scenes-redkitchen")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--compare", type=Path, default=None)
    ap.add_argument("--step", type=int, default=40)
    ap.add_argument("--count", type=int, default=25)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/embodiedsplat-conse-cache"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = SevenScenesDataset(args.data)
    gravity = scene_gravity(args.data)
    conse = create_perception("conse", cache_dir=str(args.cache), gravity=gravity)
    out = {}
    for k, i in enumerate(range(0, min(len(ds), args.step * args.count), args.step)):
        f = conse.process(resized(ds[i], 512, 384))
        out[f"ids{k}"] = f.instance_ids.numpy()
        out[f"feat{k}"] = f.instance_features.numpy()
    np.savez_compressed(args.out, **out)
    if args.compare is not None:
        ref = np.load(args.compare)
        n = len(out) // 2
        same_ids = sum(np.array_equal(out[f"ids{k}"], ref[f"ids{k}"]) for k in range(n))
        diff, cos = 0.0, 1.0
        for k in range(n):
            a, b = out[f"feat{k}"], ref[f"feat{k}"]
            if a.shape != b.shape:
                diff, cos = float("inf"), -1.0
                continue
            diff = max(diff, float(np.abs(a - b).max(initial=0.0)))
            cos = min(cos, float((a * b).sum(1).min(initial=1.0)))
        print(json.dumps({"frames": n, "identical_ids": int(same_ids), "max_abs_feature_diff": diff,
                          "min_cosine": round(cos, 7)}))


if __name__ == "__main__":
    main()
