"""``embodiedsplat`` console script.

``embodiedsplat eval SCENE_DIR --gt LABELS.ply --classes CLASSES.txt [--perception NAME] [--json PATH]``
streams a scene through the mapper and prints mIoU, mACC, per-class IoU, map size, semantic memory
and frames per second (``--variant full --features 2d|3d|ensemble``: the full variant).
``embodiedsplat synth OUT_DIR --seed N`` writes a labelled synthetic scene. ``embodiedsplat train
--out DIR`` trains the full variant's networks (docs/full-variant.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .config import MapConfig
from .errors import EmbodiedSplatError


def build_perception(name: str | None, scene_dir: str | Path, device: str = "cpu", faults: dict | None = None,
                     seed: int = 0, sim_mode: str = "realistic"):
    """``"simulated"`` (label images of ``scene_dir``; ``sim_mode`` "realistic" or "oracle"), any
    registered backend name, or None."""
    if name is None or name == "none":
        return None
    from .perception import create_perception

    if name == "simulated":
        from . import synthetic  # noqa: F401  (registers "simulated")

        return create_perception(name, device=device, scene_dir=str(scene_dir), faults=faults or {}, seed=seed,
                                 mode=sim_mode)
    return create_perception(name, device=device)


def stream(mapper, frames, max_frames: int | None = None, observer=None) -> dict:
    """Feed frames to ``mapper`` (and to ``observer.add`` when given); returns frame count, wall
    seconds and frames per second."""
    n, t0 = 0, time.perf_counter()
    for frame in frames:
        if max_frames is not None and n >= max_frames:
            break
        mapper.add_frame(frame)
        if observer is not None:
            observer.add(frame)
        n += 1
    dt = time.perf_counter() - t0
    return {"frames": n, "seconds": dt, "fps": n / dt if dt > 0 else 0.0}


def run_eval(args) -> dict:
    from .datasets import open_dataset, read_class_list, read_labelled_ply
    from .evaluation import ObservedPoints, PixelScorer, ScoredPerception, class_subset, evaluate_map, prompts
    from .mapper import OnlineMapper

    faults = json.loads(args.faults) if args.faults else None
    perception = build_perception(args.perception, args.scene, args.device, faults, args.seed, args.sim_mode)
    if perception is None:
        raise EmbodiedSplatError("eval needs --perception (e.g. 'simulated' or a backend name) for semantics")
    dataset = open_dataset(args.scene, **({"step": args.step} if args.step > 1 else {}))
    gt = read_labelled_ply(args.gt)
    names = read_class_list(args.classes)
    ids, class_names = class_subset(args.subset, names)
    emb = perception.encode_text(prompts(class_names, args.template))
    # the 2D perception's own scores, on the keyframes it processes (needs the scene's label images)
    scorer = None
    if getattr(dataset, "has_labels", False):
        scorer = PixelScorer(ids, class_names, emb)
        perception = ScoredPerception(perception, dataset, scorer)
    observer = ObservedPoints(gt.points)
    config = MapConfig(device=args.device, cache_length=args.cache_length, semantic_mode=args.semantic_mode,
                       variant=args.variant, full_checkpoint=args.checkpoint,
                       **({"ensemble_tau": args.tau} if args.tau is not None else {}))
    if args.features != "2d" and args.variant != "full":
        raise EmbodiedSplatError(f"--features {args.features} needs --variant full")
    mapper = OnlineMapper(config, perception=perception)
    run = stream(mapper, dataset, args.max_frames, observer)
    res = evaluate_map(mapper, gt, ids, class_names, None, args.template, args.cutoff, class_embeddings=emb,
                       observed=observer.mask, features=args.features)
    stats = mapper.stats()
    p2d = scorer.scores() if scorer is not None else None
    out = {
        "scene": str(args.scene), "perception": args.perception, "subset": args.subset,
        "sim_mode": args.sim_mode if args.perception == "simulated" else None,
        "miou": res.scores.miou, "macc": res.scores.macc, "coverage": res.scores.coverage,
        "miou_observed": res.observed_scores.miou, "macc_observed": res.observed_scores.macc,
        "coverage_observed": res.coverage_observed,
        "perception_pixel_acc": scorer.pixel_accuracy if scorer is not None else None,
        "perception_miou": p2d.miou if p2d is not None else None,
        "perception_frames": scorer.frames if scorer is not None else 0,
        "per_class": res.scores.per_class, "num_points": res.num_points,
        "num_gaussians": stats["num_gaussians"], "codebook_size": stats["codebook_size"],
        "semantic_bytes": stats["memory"]["semantic_bytes"], "memory": stats["memory"],
        "frames": run["frames"], "fps": run["fps"], "timings_ms": res.timings_ms, "warnings": res.warnings,
        "config": {"cache_length": args.cache_length, "semantic_mode": args.semantic_mode, "variant": args.variant,
                   "features": args.features, "ensemble_tau": config.ensemble_tau},
        "variant": args.variant, "features": args.features,
        "mean_ms_features_3d": stats["mean_ms"].get("keyframe.features_3d"),
    }
    print(res.scores.table())
    print(f"mIoU {100 * res.scores.miou:.2f}  mACC {100 * res.scores.macc:.2f}  coverage {res.scores.coverage:.3f}"
          f"  |  observed GT: mIoU {100 * res.observed_scores.miou:.2f}  coverage_observed "
          f"{res.coverage_observed:.3f}")
    if scorer is not None:
        print(f"2D perception ({scorer.frames} keyframes): pixel accuracy {100 * scorer.pixel_accuracy:.2f}  "
              f"mIoU {100 * p2d.miou:.2f}")
    print(f"Gaussians {out['num_gaussians']}  codebook {out['codebook_size']}  semantic memory "
          f"{out['semantic_bytes'] / 2**20:.2f} MiB  frames {run['frames']}  {run['fps']:.2f} fps")
    for w in res.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


def run_synth(args) -> None:
    from .synthetic import SceneSpec, generate_scene

    spec = SceneSpec(seed=args.seed, room_type=args.room_type, n_frames=args.frames, width=args.width,
                     height=args.height)
    g = generate_scene(args.out, spec)
    print(f"wrote {g.root}: {args.frames} frames, {g.num_points} GT points ({g.gt_path.name}, {g.classes_path.name})")


def _progress_bar(stage: str, step: int, total: int, loss: float) -> None:
    width = 30
    done = int(width * step / total)
    end = "\n" if step == total else ""
    print(f"\r{stage} [{'#' * done}{'.' * (width - done)}] {step}/{total} loss {loss:.4f}", end=end,
          file=sys.stderr, flush=True)


def run_train(args) -> dict:
    import shlex
    import tempfile

    import torch

    from .full import data as full_data
    from .full.model import DEFAULT_CHECKPOINT, load_checkpoint, save_checkpoint
    from .full.train import TrainConfig, record_stream, record_windows, train, write_curve

    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    seeds = [int(s) for s in args.synthetic_seeds.split(",") if s.strip()]
    # training maps use a coarser pixel grid than the default (stride 2): the networks work per
    # voxel (8 cm), so the voxels barely change and a CPU trains ~4x faster
    rec_cfg = MapConfig(stride=args.stride)
    streams, windows, sources, spaces = [], [], [], []
    enc = None
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            frames, enc = full_data.synthetic_frames(seed, args.synthetic_frames, Path(tmp), enc)
            streams.append(record_stream(frames, rec_cfg, f"synthetic seed {seed}"))
            windows += record_windows(frames, args.window, rec_cfg, f"synthetic seed {seed}")
            sources.append({"kind": "synthetic", "seed": seed, "frames": len(frames), "perception": "simulated realistic"})
            spaces.append(streams[-1].space)
            print(f"data: synthetic seed {seed}: {len(streams[-1].keyframes)} keyframes, "
                  f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if args.real_frames > 0:
        frames = full_data.real_frames(args.real_frames, args.real_step, args.real_data)
        streams.append(record_stream(frames, rec_cfg, "7scenes-redkitchen"))
        windows += record_windows(frames, args.window, rec_cfg, "7scenes-redkitchen")
        sources.append({"kind": "7scenes-redkitchen", "frames": len(frames), "step": args.real_step,
                        "perception": "conse"})
        spaces.append(streams[-1].space)
        print(f"data: 7-Scenes: {len(streams[-1].keyframes)} keyframes, {time.perf_counter() - t0:.0f} s",
              file=sys.stderr)
    data_s = time.perf_counter() - t0
    tc = TrainConfig(seed=args.seed, stage1_steps=args.stage1_steps, stage2_steps=args.stage2_steps,
                     window=args.window, threads=args.threads, batch=args.batch, rows=args.rows, drop=args.drop,
                     patch_drop=args.patch_drop)
    t1 = time.perf_counter()
    model, curve = train(streams, tc, windows, progress=None if args.quiet else _progress_bar)
    train_s = time.perf_counter() - t1
    spaces = sorted({s for s in spaces if s is not None})
    meta = {
        "command": "embodiedsplat " + " ".join(shlex.quote(a) for a in (args.argv or [])),
        "data": sources, "train_config": tc.__dict__, "record_stride": args.stride,
        "stage1_samples": sum(len(s.keyframes) for s in streams), "stage2_windows": len(windows),
        "wall_s": {"data": data_s, "train": train_s}, "torch_threads": torch.get_num_threads(),
        "final_loss": {k: (v[-1] if v else None) for k, v in curve.items()},
    }
    ck = out / DEFAULT_CHECKPOINT
    save_checkpoint(model, ck, spaces, meta)
    _, info = load_checkpoint(ck)  # what was written loads
    meta["sha256"] = info["sha256"]
    (out / "training.json").write_text(json.dumps(meta, indent=1))
    write_curve(curve, out, {"final_loss": meta["final_loss"]})
    print(f"wrote {ck} ({ck.stat().st_size / 1024:.0f} KiB), loss curve {out / 'loss_curve.png'}; data {data_s:.0f} s, "
          f"training {train_s:.0f} s")
    return meta


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="embodiedsplat", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    ev = sub.add_parser("eval", help="3D semantic segmentation (mIoU / mACC) of a scene")
    ev.add_argument("scene", help="scene folder (ScanNet export, Replica, TUM or 7-Scenes layout)")
    ev.add_argument("--gt", required=True, help="labelled PLY (x y z label)")
    ev.add_argument("--classes", required=True, help="class list (id<TAB>name per line)")
    ev.add_argument("--perception", default="simulated", help="'simulated' or a perception backend name")
    ev.add_argument("--sim-mode", default="realistic", choices=["realistic", "oracle"],
                    help="simulated perception: realistic (default) or the label oracle")
    ev.add_argument("--faults", default=None, help='simulated faults as JSON, e.g. \'{"confusion": 0.2}\'')
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--subset", default="19", help="19, 15, 10 (NYU40 subsets of the paper) or all")
    ev.add_argument("--template", default="a {} in a photo.", help="prompt template")
    ev.add_argument("--cache-length", type=int, default=6, help="L of the sparse caches")
    ev.add_argument("--semantic-mode", default="sparse", choices=["sparse", "dense"])
    ev.add_argument("--cutoff", type=float, default=3.0, help="annotation support (standard deviations)")
    ev.add_argument("--step", type=int, default=1, help="use every N-th frame")
    ev.add_argument("--max-frames", type=int, default=None)
    ev.add_argument("--device", default="cpu")
    ev.add_argument("--json", default=None, help="write the results here")
    ev.add_argument("--variant", default="fast", choices=["fast", "full"], help="fast (2D only) or full (+ 3D features)")
    ev.add_argument("--features", default="2d", choices=["2d", "3d", "ensemble"], help="what classifies (full: 3d, ensemble)")
    ev.add_argument("--tau", type=float, default=None, help="tau of the 2D-3D ensemble (default: MapConfig's)")
    ev.add_argument("--checkpoint", default=None, help="full variant weights (default: the shipped ones)")
    sy = sub.add_parser("synth", help="write a labelled synthetic scene (ScanNet export layout)")
    sy.add_argument("out")
    sy.add_argument("--seed", type=int, default=0)
    sy.add_argument("--frames", type=int, default=100)
    sy.add_argument("--width", type=int, default=320)
    sy.add_argument("--height", type=int, default=240)
    sy.add_argument("--room-type", default=None)
    tr = sub.add_parser("train", help="train the full variant's 3D networks (self-supervised, on streams)")
    tr.add_argument("--out", required=True, help="folder for the checkpoint, training.json and the loss curve")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--synthetic-seeds", default="200,201,202,203,204", help="training scene seeds (eval uses 0-2)")
    tr.add_argument("--synthetic-frames", type=int, default=30)
    tr.add_argument("--real-frames", type=int, default=30, help="7-Scenes frames (0 = none)")
    tr.add_argument("--real-step", type=int, default=10)
    tr.add_argument("--real-data", default=None, help="data root (default: $EMBODIEDSPLAT_DATA)")
    tr.add_argument("--stage1-steps", type=int, default=150)
    tr.add_argument("--stage2-steps", type=int, default=40)
    tr.add_argument("--batch", type=int, default=4, help="keyframes per stage-1 step")
    tr.add_argument("--rows", type=int, default=1024, help="Gaussians per keyframe in the loss (sampled)")
    tr.add_argument("--drop", type=float, default=0.1, help="stage-1 masking: P(an instance loses its 2D feature)")
    tr.add_argument("--patch-drop", type=float, default=0.3, help="stage-1 masking: P(a 32 cm cell loses its 2D features)")
    tr.add_argument("--window", type=int, default=8, help="keyframes per stage-2 stream")
    tr.add_argument("--stride", type=int, default=4, help="pixel stride of the training maps")
    tr.add_argument("--threads", type=int, default=1, help="torch threads (1: best on a shared machine)")
    tr.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    args.argv = list(argv) if argv is not None else sys.argv[1:]
    try:
        if args.command == "eval":
            run_eval(args)
        elif args.command == "train":
            run_train(args)
        else:
            run_synth(args)
    except EmbodiedSplatError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
