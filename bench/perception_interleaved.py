"""The ``conse`` backend against ``conse-dense`` and the bare EfficientNet-Lite0 forward, interleaved.

Process CPU time, one torch thread, 512x384 7-Scenes frames 0, 333, 666, 999, ``--rounds`` rounds in
which each pipeline runs once per frame in turn: on a loaded shared machine the ratios measured in
one run are what mean something (an idle machine's figure for one of them gives the others). Also
the structure prior's two parts (``split`` and ``label``). Prints min / median CPU ms and the load
average before and after; ``--json`` writes them.

Usage: ``python bench/perception_interleaved.py [--rounds 3] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch
from _common import add_json_argument, machine_info, scene_gravity, write_json
from perception import resized

from embodiedsplat.datasets import SevenScenesDataset, default_data_root
from embodiedsplat.perception import create_perception


def cpu_ms(fn) -> float:
    c = time.process_time()
    fn()
    return (time.process_time() - c) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data_root() / "7scenes-redkitchen")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/embodiedsplat-conse-cache"))
    add_json_argument(ap)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = SevenScenesDataset(args.data)
    gravity = scene_gravity(args.data)
    conse = create_perception("conse", cache_dir=str(args.cache), gravity=gravity, threads=1)
    dense = create_perception("conse-dense", cache_dir=str(args.cache), threads=1)
    frames = [resized(ds[i], 512, 384) for i in (0, 333, 666, 999)]
    for f in frames:  # warm-up; the structure prior also learns the floor and the base-unit fronts
        conse.process(f)
        dense.process(f)
    x = torch.rand(1, 3, 384, 512)
    res: dict[str, list[float]] = {k: [] for k in ("conse", "conse_dense", "forward", "split", "structure")}
    load0 = os.getloadavg()
    with torch.inference_mode():
        for _ in range(args.rounds):
            for f in frames:
                res["conse"].append(cpu_ms(lambda f=f: conse.process(f)))
                res["conse_dense"].append(cpu_ms(lambda f=f: dense.process(f)))
                res["forward"].append(cpu_ms(lambda: conse.extractor.model.features(x)))
                ids = conse.segmenter.segment(f)
                res["split"].append(cpu_ms(lambda f=f, ids=ids: conse.extractor.structure.split(f, ids)))
                res["structure"].append(cpu_ms(lambda f=f, ids=ids: conse.extractor.structure.label(f, ids)))
    load1 = os.getloadavg()
    out = {"machine": machine_info(), "loadavg_start": load0, "loadavg_end": load1, "rounds": args.rounds}
    for k, v in res.items():
        out[f"{k}_cpu_min_ms"], out[f"{k}_cpu_median_ms"] = float(min(v)), float(np.median(v))
        print(f"{k:12s} CPU ms min {min(v):7.1f}  median {np.median(v):7.1f}")
    out["conse_over_dense"] = out["conse_cpu_median_ms"] / out["conse_dense_cpu_median_ms"]
    print(f"conse / conse-dense = {out['conse_over_dense']:.2f}; load average {load0[0]:.1f} -> {load1[0]:.1f}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
