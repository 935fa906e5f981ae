"""How far the ``conse`` segment crops' ConSE features stray from the classifier's native 224 px, per crop size.

For the segments the ``conse`` backend would crop (not claimed by the structure prior, the largest
``max_crops``) on ten kitchen frames (50, 150, ..., 950, none of them a contact-sheet view), each box is
cropped at 224 / 128 / 96 / 80 / 64 px; printed: the median / mean / 10th-percentile cosine of each size's
ConSE feature to the 224-px one, and how often the top-1 ImageNet class equals 224 px's. A measure of
what a smaller crop loses, not of recognition quality (there are no labels).
Usage: ``python bench/perception_crop_fidelity.py [--json PATH]``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import torch
from _common import add_json_argument, scene_gravity, write_json
from perception import resized

from embodiedsplat.datasets import SevenScenesDataset, default_data_root
from embodiedsplat.perception import create_perception
from embodiedsplat.perception.pooling import crop_boxes, instance_boxes

SIZES = (224, 128, 96, 80, 64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data_root() / "7scenes-redkitchen")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/embodiedsplat-conse-cache"))
    add_json_argument(ap)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = SevenScenesDataset(args.data)
    gravity = scene_gravity(args.data)
    conse = create_perception("conse", cache_dir=str(args.cache), gravity=gravity)
    ex = conse.extractor
    cos: dict[int, list[float]] = {s: [] for s in SIZES}
    top1: dict[int, list[bool]] = {s: [] for s in SIZES}
    with torch.inference_mode():
        for i in range(50, len(ds), 100):
            f = resized(ds[i], 512, 384)
            ids = ex.split_segments(f, conse.segmenter.segment(f))
            carved = ex._carved
            ex._carved = None
            M = int(ids.max()) + 1
            lab = ex.structure.label(f, ids, carved[1] if carved else None)
            area = torch.bincount(ids[ids >= 0], minlength=M)
            todo = torch.nonzero((lab.confidence < ex.structure_skip) & (area > 0)).flatten()
            todo = todo[torch.argsort(area[todo], descending=True, stable=True)][: ex.max_crops]
            img = ex._image(f)
            boxes = instance_boxes(ids, M)[todo]
            feats = {}
            for s in SIZES:
                crops = crop_boxes(img[0], boxes, s, ex.crop_margin, square=True)
                logits = ex.model.classify(ex.model.features(crops).mean((2, 3)))
                feats[s] = (ex.embed_logits(logits), logits.argmax(-1))
            for s in SIZES:
                cos[s] += (feats[s][0] * feats[224][0]).sum(-1).tolist()
                top1[s] += (feats[s][1] == feats[224][1]).tolist()
    out = {"crops": len(cos[224]), "loadavg": os.getloadavg()[0], "sizes": {}}
    for s in SIZES:
        c = np.asarray(cos[s])
        out["sizes"][s] = {"cos_median": float(np.median(c)), "cos_mean": float(c.mean()),
                           "cos_p10": float(np.percentile(c, 10)), "top1_equal": float(np.mean(top1[s]))}
        print(f"{s:4d} px: cosine to 224 px median {np.median(c):.3f} mean {c.mean():.3f} p10 "
              f"{np.percentile(c, 10):.3f}; top-1 = 224 px's {np.mean(top1[s]):.2f}  (n={len(c)})")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
