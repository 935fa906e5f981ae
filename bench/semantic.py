"""Synthetic 3D semantic segmentation benchmark: what recognition errors do to the map.

    python bench/semantic.py [--scenes 3] [--frames 40] [--seed 0] [--perceptions realistic,...]
        [--configs L6,L6_feature,...] [--workers 3] [--json out.json]

Generates labelled synthetic scenes (into a temporary folder; evaluation seeds ``--seed`` ..
``--seed + scenes - 1``, default 0-2; the realistic perception's defaults were calibrated on seeds
100-104, disjoint), perceives every frame once per perception, streams the same perceived frames
through one mapper per configuration, annotates the GT points (Mahalanobis-weighted logits,
supp. A.1) and reports, averaged over scenes:

- beside each 3D figure the perception's own 2D pixel accuracy and mIoU on the label images;
- mIoU on all GT points and on the GT points some frame observes (``coverage_observed``);
- semantic memory and query time.

Perceptions: ``realistic`` (the default simulated perception: persistent per-object confusions,
mixed features, partial / merged masks), ``realistic-strong`` (``Faults.strong()``), ``oracle`` (the
previous benchmark: class-name features, per-view faults) and ``conse-dense`` (the embedded default
real perception on the synthetic frames). Sparse runs store the weight cache in float16.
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
from embodiedsplat.evaluation import (  # noqa: E402
    ObservedPoints, PixelScorer, class_subset, evaluate_map, prompts,
)
from embodiedsplat.synthetic import SceneSpec, generate_scene  # noqa: E402
from embodiedsplat.synthetic.perception import Faults, SimulatedPerception  # noqa: E402

# the rule is explicit in every sparse row: "L<n>" = the official code's per-entry softmax, "L<n>_feature" =
# softmax of the fused score (MapConfig's default, the rule the dense baseline uses)
CONFIGS = {**{f"L{n}": dict(cache_length=n, classify_rule="entry-softmax") for n in (2, 4, 6, 8)},
           **{f"L{n}_feature": dict(cache_length=n, classify_rule="feature-softmax") for n in (2, 4, 6, 8)},
           # the default rule with labels averaged over superpoints (MapConfig.smoothing)
           "L6_superpoints": dict(cache_length=6, classify_rule="feature-softmax", smoothing="superpoints"),
           "dense": dict(semantic_mode="dense")}

# perception -> (how to build it, the configurations it runs)
PERCEPTIONS = {
    "realistic": (dict(mode="realistic", faults=Faults()),
                  ["L2", "L6", "L2_feature", "L4_feature", "L6_feature", "L8_feature", "L6_superpoints",
                   "dense"]),
    "realistic-strong": (dict(mode="realistic", faults=Faults.strong()),
                         ["L6", "L6_feature", "L6_superpoints", "dense"]),
    "oracle": (dict(mode="oracle", faults=Faults()), ["L6", "L6_feature", "dense"]),
    "conse-dense": (None, ["L6", "L6_feature", "dense"]),
}


def query_ms(mapper: OnlineMapper, text: torch.Tensor, reps: int = 3) -> float:
    mapper.query(text)
    t0 = time.perf_counter()
    for _ in range(reps):
        mapper.query(text)
    return 1e3 * (time.perf_counter() - t0) / reps


def make_perception(name: str, root: Path, device: str, holder: dict):
    spec, _ = PERCEPTIONS[name]
    if spec is None:  # the embedded default real perception
        if "real" not in holder:
            from embodiedsplat.perception import create_perception

            holder["real"] = create_perception(name, device=device)
        return holder["real"]
    p = SimulatedPerception(root, spec["faults"], seed=0, text_encoder=holder.get("enc"), device=device,
                            mode=spec["mode"])
    holder["enc"] = p.text_encoder
    return p


def configs_of(name: str, only) -> list[str]:
    return [k for k in PERCEPTIONS[name][1] if only is None or k in only]


def run_perception(name: str, root: Path, gt, observed: np.ndarray, device: str, holder: dict, log,
                   only=None) -> dict:
    perception = make_perception(name, root, device, holder)
    ds = ScanNetDataset(root)
    ids, names = class_subset(19)
    emb = perception.encode_text(prompts(names))
    scorer = PixelScorer(ids, names, emb)
    t0 = time.perf_counter()
    frames = []
    for i, f in enumerate(ds):
        out = perception.process(f)
        if out.has_perception and out.embedding_space is None:
            out = out.with_perception(out.instance_ids, out.instance_features, perception.space)
        scorer.add_frame(out, ds.labels(i)[0])
        frames.append(out)
    p2d = scorer.scores()
    res: dict = {"perception_s": time.perf_counter() - t0, "frames": len(frames),
                 "perception_pixel_acc": scorer.pixel_accuracy, "perception_miou": p2d.miou,
                 "perception_mask_coverage": p2d.coverage}
    log(f"  {name}: 2D pixel acc {100 * scorer.pixel_accuracy:.2f}  2D mIoU {100 * p2d.miou:.2f}  "
        f"({res['perception_s']:.1f} s)")
    for key in configs_of(name, only):
        cfg = CONFIGS[key]
        weights = "float32" if key == "dense" else "float16"
        mapper = OnlineMapper(MapConfig(device=device, semantic_weight_dtype=weights, **cfg))
        t0 = time.perf_counter()
        for f in frames:
            mapper.add_frame(f)
        map_s = time.perf_counter() - t0
        r = evaluate_map(mapper, gt, ids, names, None, class_embeddings=emb, observed=observed)
        st = mapper.stats()
        mem = st["memory"]
        M, K, D = st["num_gaussians"], st["codebook_size"], st["feature_dim"]
        L = cfg.get("cache_length", 6)
        fp32 = M * D * 4 if key == "dense" else M * (L - 1) * 8 + K * D * 4
        res[key] = {
            "miou": r.scores.miou, "macc": r.scores.macc, "coverage": r.scores.coverage,
            "miou_observed": r.observed_scores.miou, "coverage_observed": r.coverage_observed,
            "per_class": {k: v["iou"] for k, v in r.scores.per_class.items()},
            "num_gaussians": M, "codebook_size": K, "semantic_bytes": mem["semantic_bytes"],
            "semantic_bytes_fp32": fp32, "query_ms": query_ms(mapper, emb.to(device)), "map_fps": len(frames) / map_s,
        }
        log(f"    {key:>10}: mIoU {100 * r.scores.miou:6.2f}  observed {100 * r.observed_scores.miou:6.2f}  "
            f"mACC {100 * r.scores.macc:6.2f}  M {M}  K {K}  sem {mem['semantic_bytes'] / 2**20:7.2f} MiB  "
            f"query {res[key]['query_ms']:.2f} ms")
    return res


def run_scene(job) -> dict:
    """Generate one scene (seed) into a temporary folder and run every chosen perception on it."""
    s, frames, chosen, device, threads, only = job
    if threads:
        torch.set_num_threads(threads)

    def log(msg):
        print(f"[seed {s}] {msg}", flush=True)

    holder: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        g = generate_scene(Path(tmp) / f"scene{s}", SceneSpec(seed=s, n_frames=frames))
        gt = read_labelled_ply(g.gt_path)
        obs = ObservedPoints(gt.points)
        for f in ScanNetDataset(g.root):
            obs.add(f)
        log(f"generated {frames} frames, {g.num_points} GT points in {time.perf_counter() - t0:.1f} s; "
            f"observed by some frame {100 * obs.mask.mean():.1f}%")
        row = {"seed": s, "observed_fraction": float(obs.mask.mean())}
        for p in chosen:
            row[p] = run_perception(p, g.root, gt, obs.mask, device, holder, log, only)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0, help="first scene seed (evaluation seeds; tuning used 100-104)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--perceptions", default=",".join(PERCEPTIONS), help="comma-separated subset of "
                    + ", ".join(PERCEPTIONS))
    ap.add_argument("--configs", default=None, help="comma-separated subset of the configurations (default: all "
                    "of each perception): " + ", ".join(CONFIGS))
    ap.add_argument("--workers", type=int, default=1, help="scenes run in parallel processes")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    chosen = [p.strip() for p in args.perceptions.split(",") if p.strip()]
    for p in chosen:
        if p not in PERCEPTIONS:
            ap.error(f"--perceptions: unknown {p!r} (known: {', '.join(PERCEPTIONS)})")
    only = None if args.configs is None else {c.strip() for c in args.configs.split(",") if c.strip()}
    if only is not None and only - set(CONFIGS):
        ap.error(f"--configs: unknown {sorted(only - set(CONFIGS))} (known: {', '.join(CONFIGS)})")

    def log(msg):
        print(msg, flush=True)

    seeds = list(range(args.seed, args.seed + args.scenes))
    jobs = [(s, args.frames, chosen, args.device, 1 if args.workers > 1 else 0, only) for s in seeds]
    if args.workers > 1:  # one scene per process (torch single-threaded in each)
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(args.workers, len(jobs))) as pool:
            per_scene = pool.map(run_scene, jobs)
    else:
        per_scene = [run_scene(j) for j in jobs]
    warnings = []
    summary: dict = {"scenes": args.scenes, "seeds": [r["seed"] for r in per_scene], "tuning_seeds": [100, 101, 102, 103, 104],
                     "frames_per_scene": args.frames, "device": args.device, "subset": 19, "per_scene": per_scene}
    log("\nperception         config   2D acc  2D mIoU   mIoU  mIoU obs  cov obs   mACC  sem MiB  query ms")
    for p in chosen:
        rows = [r[p] for r in per_scene]
        agg = {k: float(np.mean([r[k] for r in rows])) for k in ("perception_pixel_acc", "perception_miou")}
        for key in configs_of(p, only):
            agg[key] = {k: float(np.mean([r[key][k] for r in rows]))
                        for k in ("miou", "macc", "miou_observed", "coverage_observed", "semantic_bytes", "query_ms")}
            a = agg[key]
            log(f"{p:<18} {key:>10} {100 * agg['perception_pixel_acc']:7.2f} {100 * agg['perception_miou']:7.2f} "
                f"{100 * a['miou']:7.2f} {100 * a['miou_observed']:8.2f} {a['coverage_observed']:8.3f} "
                f"{100 * a['macc']:6.2f} {a['semantic_bytes'] / 2**20:8.2f} {a['query_ms']:9.2f}")
            if a["coverage_observed"] < 0.9:
                warnings.append(f"{p}/{key}: observed coverage {a['coverage_observed']:.3f} < 0.9")
        if "L6" in agg and "dense" in agg:
            agg["miou_gap_L6_dense"] = agg["L6"]["miou"] - agg["dense"]["miou"]
            if "L6_feature" in agg:  # the default rule
                agg["miou_gap_L6_feature_dense"] = agg["L6_feature"]["miou"] - agg["dense"]["miou"]
        summary[p] = agg
    summary["warnings"] = warnings
    for w in warnings:
        log(f"warning: {w}")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
