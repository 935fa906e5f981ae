"""The ``conse`` backend's CPU time per stage, one torch thread, on 512x384 7-Scenes frames 0, 333, 666, 999.

Prints one JSON line: ``process_cpu`` / ``process_wall`` (median ms of ``Perception.process``), and the
stages timed one by one on the same frames: ``segment`` (geometric segmenter), ``split`` (worktop / sink
split), ``label`` (the structure prior's rules), ``extract`` (label + crops + classifier + blend) and
``image`` = extract - label; the load average before and after and torch's thread count at the end.

To compare two versions of the engine, run it alternately from each tree (old / new interleaved), e.g.
``git archive OLD src bench | tar -x -C /tmp/old`` and then, three times,
``PYTHONPATH=/tmp/old/src python bench/perception_stages.py --tag old; PYTHONPATH=src python
bench/perception_stages.py --tag new`` (this file must exist in the new tree only: it imports
``perception.resized`` from its own folder).
Usage: ``python bench/perception_stages.py [--rounds 3] [--tag T] [--crop PX]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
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
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--tag", default="")
    ap.add_argument("--crop", type=int, default=None, help="segment_crop_size (default: the backend's)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/embodiedsplat-conse-cache"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = SevenScenesDataset(args.data)
    gravity = scene_gravity(args.data)
    options = {} if args.crop is None else {"segment_crop_size": args.crop}
    conse = create_perception("conse", cache_dir=str(args.cache), gravity=gravity, **options)
    frames = [resized(ds[i], 512, 384) for i in (0, 333, 666, 999)]
    for f in frames:  # warm-up; the structure prior learns the floor and the base-unit fronts
        conse.process(f)
    st, ex = conse.extractor.structure, conse.extractor

    def timed(fn):
        c, w = time.process_time(), time.perf_counter()
        r = fn()
        return (time.process_time() - c) * 1e3, (time.perf_counter() - w) * 1e3, r

    rows: dict[str, list[float]] = {k: [] for k in ("process_cpu", "process_wall", "segment", "split", "label",
                                                     "extract")}
    load0 = os.getloadavg()[0]
    with torch.inference_mode():
        for _ in range(args.rounds):
            for f in frames:
                c, w, _ = timed(lambda f=f: conse.process(f))
                rows["process_cpu"].append(c)
                rows["process_wall"].append(w)
                c, _, ids = timed(lambda f=f: conse.segmenter.segment(f))
                rows["segment"].append(c)
                c, _, ids2 = timed(lambda f=f, ids=ids: ex.split_segments(f, ids))
                rows["split"].append(c)
                carved = ex._carved
                c, _, _ = timed(lambda f=f, ids2=ids2, carved=carved: st.label(f, ids2, carved[1] if carved else None))
                rows["label"].append(c)
                ex._carved = carved  # extract() labels the carved segments by the rule that carved them
                c, _, _ = timed(lambda f=f, ids2=ids2: ex.extract(f, ids2))
                rows["extract"].append(c)
    out = {k: round(float(np.median(v)), 1) for k, v in rows.items()}
    out["image"] = round(out["extract"] - out["label"], 1)
    out["load"] = [round(load0, 1), round(os.getloadavg()[0], 1)]
    out["torch_threads"] = torch.get_num_threads()
    print(args.tag, json.dumps(out))


if __name__ == "__main__":
    main()
