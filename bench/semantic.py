"""Synthetic 3D semantic segmentation benchmark: cache length L = 2, 4, 6, 11 vs the dense baseline.

    python bench/semantic.py [--scenes 3] [--frames 40] [--json out.json]

Generates labelled synthetic scenes (into a temporary folder), runs the simulated perception with
its default faults once per scene, streams the same perceived frames through one mapper per
configuration, annotates the GT points (Mahalanobis-weighted logits, supp. A.1) and reports mIoU /
mACC (19 NYU40 classes, those present), semantic memory and query time, averaged over scenes.
Sparse runs store the weight cache in float16 (``semantic_weight_dtype``); the float32 size is
reported too. The dense baseline keeps a D-dim confidence-weighted feature per Gaussian (eq. 3).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from embodiedsplat import MapConfig, OnlineMapper  # noqa: E402
from embodiedsplat.datasets import ScanNetDataset, read_labelled_ply  # noqa: E402
from embodiedsplat.evaluation import class_subset, evaluate_map, prompts  # noqa: E402
from embodiedsplat.synthetic import SceneSpec, generate_scene  # noqa: E402
from embodiedsplat.synthetic.perception import Faults, SimulatedPerception  # noqa: E402

CONFIGS = {"L2": dict(cache_length=2), "L4": dict(cache_length=4), "L6": dict(cache_length=6),
           "L11": dict(cache_length=11),
           # the same sparse field classified like the dense baseline (softmax of the fused score)
           "L6_feature": dict(cache_length=6, classify_rule="feature-softmax"),
           "dense": dict(semantic_mode="dense")}


def query_ms(mapper: OnlineMapper, text: torch.Tensor, reps: int = 5) -> float:
    mapper.query(text)
    t0 = time.perf_counter()
    for _ in range(reps):
        mapper.query(text)
    return 1e3 * (time.perf_counter() - t0) / reps


def run_scene(root: Path, gt_path: Path, device: str, encoder_holder: dict, log) -> dict:
    perception = SimulatedPerception(root, Faults(), seed=0, text_encoder=encoder_holder.get("enc"), device=device)
    encoder_holder["enc"] = perception.text_encoder
    t0 = time.perf_counter()
    frames = [perception.process(f) for f in ScanNetDataset(root)]
    perceive_s = time.perf_counter() - t0
    gt = read_labelled_ply(gt_path)
    ids, names = class_subset(19)
    emb = perception.encode_text(prompts(names))
    out = {"perception_s": perceive_s, "frames": len(frames)}
    for key, cfg in CONFIGS.items():
        weights = "float32" if key == "dense" else "float16"
        mapper = OnlineMapper(MapConfig(device=device, semantic_weight_dtype=weights, **cfg))
        t0 = time.perf_counter()
        for f in frames:
            mapper.add_frame(f)
        map_s = time.perf_counter() - t0
        res = evaluate_map(mapper, gt, ids, names, None, class_embeddings=emb)
        st = mapper.stats()
        mem = st["memory"]
        M, K, D = st["num_gaussians"], st["codebook_size"], st["feature_dim"]
        L = cfg.get("cache_length", 6)
        fp32 = M * D * 4 if key == "dense" else M * (L - 1) * 8 + K * D * 4
        out[key] = {
            "miou": res.scores.miou, "macc": res.scores.macc, "coverage": res.scores.coverage,
            "per_class": {k: v["iou"] for k, v in res.scores.per_class.items()},
            "num_gaussians": M, "codebook_size": K, "semantic_bytes": mem["semantic_bytes"],
            "semantic_bytes_fp32": fp32, "dense_equivalent_bytes": mem["dense_equivalent_bytes"],
            "query_ms": query_ms(mapper, emb.to(device)), "map_fps": len(frames) / map_s,
            "annotate_ms": res.timings_ms["annotate"],
        }
        log(f"  {key:>5}: mIoU {100 * res.scores.miou:6.2f}  mACC {100 * res.scores.macc:6.2f}  M {M}  K {K}  "
            f"sem {mem['semantic_bytes'] / 2**20:7.2f} MiB  query {out[key]['query_ms']:.2f} ms  "
            f"{out[key]['map_fps']:.1f} fps")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0, help="first scene seed")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    def log(msg):
        print(msg, flush=True)

    per_scene, holder = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for s in range(args.seed, args.seed + args.scenes):
            t0 = time.perf_counter()
            g = generate_scene(Path(tmp) / f"scene{s}", SceneSpec(seed=s, n_frames=args.frames))
            log(f"scene {s}: generated {args.frames} frames, {g.num_points} GT points in "
                f"{time.perf_counter() - t0:.1f} s")
            per_scene.append(run_scene(g.root, g.gt_path, args.device, holder, log))
    summary: dict = {"scenes": args.scenes, "frames_per_scene": args.frames, "device": args.device,
                     "subset": 19, "faults": "default", "per_scene": per_scene}
    for key in CONFIGS:
        rows = [r[key] for r in per_scene]
        name = key if key == "dense" else key
        summary[f"miou_{name}"] = float(np.mean([r["miou"] for r in rows]))
        summary[f"macc_{name}"] = float(np.mean([r["macc"] for r in rows]))
        summary[f"semantic_mib_{name}"] = float(np.mean([r["semantic_bytes"] for r in rows]) / 2**20)
        summary[f"semantic_mib_fp32_{name}"] = float(np.mean([r["semantic_bytes_fp32"] for r in rows]) / 2**20)
        summary[f"query_ms_{name}"] = float(np.mean([r["query_ms"] for r in rows]))
    dense = np.mean([r["dense"]["semantic_bytes"] for r in per_scene])
    for key in CONFIGS:
        if key != "dense":
            summary[f"compression_{key}"] = float(dense / np.mean([r[key]["semantic_bytes"] for r in per_scene]))
            summary[f"compression_fp32_{key}"] = float(
                dense / np.mean([r[key]["semantic_bytes_fp32"] for r in per_scene]))
    summary["miou_gap_L6_dense"] = summary["miou_L6"] - summary["miou_dense"]
    summary["miou_gap_L6_feature_dense"] = summary["miou_L6_feature"] - summary["miou_dense"]
    log("\nconfig    mIoU    mACC   sem MiB (fp32)   x less   query ms")
    for key in CONFIGS:
        comp = summary.get(f"compression_{key}", 1.0)
        log(f"{key:>6} {100 * summary[f'miou_{key}']:7.2f} {100 * summary[f'macc_{key}']:7.2f} "
            f"{summary[f'semantic_mib_{key}']:8.2f} ({summary[f'semantic_mib_fp32_{key}']:6.2f}) {comp:8.1f} "
            f"{summary[f'query_ms_{key}']:9.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
