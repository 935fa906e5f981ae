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

The full variant (``full``: 2D field + 3D feature field with the shipped weights) is classified with
2D, 3D and ensemble features; the top-level JSON keys ``miou_full_2d``, ``miou_full_3d``,
``miou_full_ensemble``, ``macc_full_*`` and ``keyframes_per_s_full`` are those of the realistic
perception (the same keys per perception under its own entry). The shipped weights were trained on
seeds 200-204 and 7-Scenes frames, disjoint from the evaluation seeds (``--full-checkpoint``: other weights).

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
           "dense": dict(semantic_mode="dense"),
           # the full variant (L = 6): 2D field + 3D feature field, classified three ways
           "full": dict(variant="full")}
FULL_FEATURES = ("2d", "3d", "ensemble")
TAUS: tuple[float, ...] = ()
"""Extra ensemble exponents swept on the same full-variant map (``--taus``; none by default)."""

# perception -> (how to build it, the configurations it runs)
PERCEPTIONS = {
    "realistic": (dict(mode="realistic", faults=Faults()),
                  ["L2", "L6", "L2_feature", "L4_feature", "L6_feature", "L8_feature", "L6_superpoints",
                   "dense", "full"]),
    "realistic-strong": (dict(mode="realistic", faults=Faults.strong()),
                         ["L6", "L6_feature", "L6_superpoints", "dense"]),
    "oracle": (dict(mode="oracle", faults=Faults()), ["L6", "L6_feature", "dense", "full"]),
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


def run_perception(name: str, root: Path, gt, observed: np.ndarray, device: str, holder: dict, log,
                   keys: list[str] | None = None, taus=()) -> dict:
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
    for key in PERCEPTIONS[name][1] if keys is None else keys:
        cfg = CONFIGS[key]
        weights = "float32" if key == "dense" else "float16"
        mapper = OnlineMapper(MapConfig(device=device, semantic_weight_dtype=weights, **cfg))
        t0 = time.perf_counter()
        for f in frames:
            mapper.add_frame(f)
        map_s = time.perf_counter() - t0
        r = evaluate_map(mapper, gt, ids, names, None, class_embeddings=emb, observed=observed)
        st = mapper.stats()
        if key == "full":
            res[key] = run_full(mapper, gt, ids, names, emb, observed, map_s, st, log, taus)
            continue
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


def run_full(mapper, gt, ids, names, emb, observed, map_s, st, log, taus=()) -> dict:
    """The full variant's map classified with 2D, 3D and ensemble features; keyframes/s of its ingest."""
    out = {"num_gaussians": st["num_gaussians"], "keyframes": st["keyframes"],
           "keyframes_per_s": st["keyframes"] / map_s, "field_3d_bytes": st["memory"]["field_3d_bytes"],
           "semantic_bytes": st["memory"]["semantic_bytes"],
           "features_3d_ms_per_keyframe": st["mean_ms"].get("keyframe.features_3d", 0.0),
           "keyframe_ms": st["mean_ms"].get("keyframe.total", 0.0)}
    for feat in FULL_FEATURES:
        r = evaluate_map(mapper, gt, ids, names, None, class_embeddings=emb, observed=observed, features=feat)
        out[feat] = {"miou": r.scores.miou, "macc": r.scores.macc, "miou_observed": r.observed_scores.miou,
                     "coverage_observed": r.coverage_observed, "query_ms": query_ms_features(mapper, emb, feat)}
    out["ensemble_by_tau"] = {}
    for tau in taus:  # the ensemble's exponent, swept on the same map (the default is MapConfig's)
        r = evaluate_map(mapper, gt, ids, names, None, class_embeddings=emb, observed=observed, features="ensemble",
                         tau=tau)
        out["ensemble_by_tau"][f"{tau:g}"] = {"miou": r.scores.miou, "macc": r.scores.macc}
    log(f"    {'full':>10}: mIoU 2d {100 * out['2d']['miou']:6.2f}  3d {100 * out['3d']['miou']:6.2f}  "
        f"ensemble {100 * out['ensemble']['miou']:6.2f}  |  mACC 2d {100 * out['2d']['macc']:6.2f}  "
        f"3d {100 * out['3d']['macc']:6.2f}  ensemble {100 * out['ensemble']['macc']:6.2f}  "
        f"{out['keyframes_per_s']:.2f} keyframes/s ({out['features_3d_ms_per_keyframe']:.0f} ms 3D per keyframe)")
    return out


def query_ms_features(mapper, text, features: str, reps: int = 1) -> float:
    mapper.query(text, features=features)
    t0 = time.perf_counter()
    for _ in range(reps):
        mapper.query(text, features=features)
    return 1e3 * (time.perf_counter() - t0) / reps


def run_scene(job) -> dict:
    """Generate one scene (seed) into a temporary folder and run every chosen perception on it."""
    s, frames, chosen, device, threads, keys, taus, full_checkpoint = job
    if full_checkpoint:  # (set here: a spawned worker re-imports this module)
        CONFIGS["full"] = dict(variant="full", full_checkpoint=full_checkpoint)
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
            row[p] = run_perception(p, g.root, gt, obs.mask, device, holder, log, keys[p], taus)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0, help="first scene seed (evaluation seeds; tuning used 100-104)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--perceptions", default=",".join(PERCEPTIONS), help="comma-separated subset of "
                    + ", ".join(PERCEPTIONS))
    ap.add_argument("--workers", type=int, default=1, help="scenes run in parallel processes")
    ap.add_argument("--configs", default=None, help="comma-separated subset of the configurations (default: all "
                    "of each perception), e.g. L6,full: " + ", ".join(CONFIGS))
    ap.add_argument("--threads", type=int, default=0, help="torch threads per process (0: torch's default; 1 is "
                    "fastest on a shared machine)")
    ap.add_argument("--taus", default=None, help="comma-separated extra ensemble exponents to sweep on the full map")
    ap.add_argument("--full-checkpoint", default=None, help="full-variant weights (default: the shipped ones)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    if args.configs:
        keep = {c.strip() for c in args.configs.split(",") if c.strip()}
        unknown = keep - set(CONFIGS)
        if unknown:
            ap.error(f"--configs: unknown {sorted(unknown)} (known: {', '.join(CONFIGS)})")
        for name, (spec, keys) in list(PERCEPTIONS.items()):
            PERCEPTIONS[name] = (spec, [k for k in keys if k in keep])
    chosen = [p.strip() for p in args.perceptions.split(",") if p.strip()]
    for p in chosen:
        if p not in PERCEPTIONS:
            ap.error(f"--perceptions: unknown {p!r} (known: {', '.join(PERCEPTIONS)})")

    def log(msg):
        print(msg, flush=True)

    seeds = list(range(args.seed, args.seed + args.scenes))
    keys = {p: PERCEPTIONS[p][1] for p in chosen}
    taus = tuple(float(t) for t in args.taus.split(",") if t.strip()) if args.taus else TAUS
    jobs = [(s, args.frames, chosen, args.device, args.threads or (1 if args.workers > 1 else 0), keys, taus,
             args.full_checkpoint) for s in seeds]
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
        for key in PERCEPTIONS[p][1]:
            if key == "full":
                agg[key] = {feat: {k: float(np.mean([r[key][feat][k] for r in rows]))
                                   for k in ("miou", "macc", "miou_observed", "query_ms")} for feat in FULL_FEATURES}
                for k in ("keyframes_per_s", "features_3d_ms_per_keyframe", "keyframe_ms", "field_3d_bytes"):
                    agg[key][k] = float(np.mean([r[key][k] for r in rows]))
                agg[key]["ensemble_by_tau"] = {t: {k: float(np.mean([r[key]["ensemble_by_tau"][t][k] for r in rows]))
                                                   for k in ("miou", "macc")} for t in rows[0][key]["ensemble_by_tau"]}
                if agg[key]["ensemble_by_tau"]:
                    log(f"{p:<18} full ensemble mIoU by tau: " + "  ".join(
                    f"{t}: {100 * v['miou']:.2f}" for t, v in agg[key]["ensemble_by_tau"].items()))
                a = agg[key]
                for feat in FULL_FEATURES:
                    log(f"{p:<18} {'full/' + feat:>10} {100 * agg['perception_pixel_acc']:7.2f} "
                        f"{100 * agg['perception_miou']:7.2f} {100 * a[feat]['miou']:7.2f} "
                        f"{100 * a[feat]['miou_observed']:8.2f} {'':>8} {100 * a[feat]['macc']:6.2f} {'':>8} "
                        f"{a[feat]['query_ms']:9.2f}")
                continue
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
        if "full" in agg:  # the figures the full-variant issue asks for, per perception
            keys = {f"miou_full_{f}": agg["full"][f]["miou"] for f in FULL_FEATURES}
            keys |= {f"macc_full_{f}": agg["full"][f]["macc"] for f in FULL_FEATURES}
            keys["keyframes_per_s_full"] = agg["full"]["keyframes_per_s"]
            agg.update(keys)
            if p == "realistic":
                summary.update(keys)
    summary["warnings"] = warnings
    for w in warnings:
        log(f"warning: {w}")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
