"""``embodiedsplat`` console script.

``embodiedsplat eval SCENE_DIR --gt LABELS.ply --classes CLASSES.txt [--perception NAME] [--json PATH]``
streams a scene through the mapper and prints mIoU, mACC, per-class IoU, map size, semantic memory
and frames per second. ``embodiedsplat synth OUT_DIR --seed N`` writes a labelled synthetic scene.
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
    config = MapConfig(device=args.device, cache_length=args.cache_length, semantic_mode=args.semantic_mode)
    mapper = OnlineMapper(config, perception=perception)
    run = stream(mapper, dataset, args.max_frames, observer)
    res = evaluate_map(mapper, gt, ids, class_names, None, args.template, args.cutoff, class_embeddings=emb,
                       observed=observer.mask)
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
        "config": {"cache_length": args.cache_length, "semantic_mode": args.semantic_mode},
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
    sy = sub.add_parser("synth", help="write a labelled synthetic scene (ScanNet export layout)")
    sy.add_argument("out")
    sy.add_argument("--seed", type=int, default=0)
    sy.add_argument("--frames", type=int, default=100)
    sy.add_argument("--width", type=int, default=320)
    sy.add_argument("--height", type=int, default=240)
    sy.add_argument("--room-type", default=None)
    args = parser.parse_args(argv)
    try:
        if args.command == "eval":
            run_eval(args)
        else:
            run_synth(args)
    except EmbodiedSplatError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
