"""Fusion old vs new, interleaved in one process, and the two maps compared order-independently.

The engine of git ref ``--old-ref`` is extracted (``git archive``) into a temporary directory as the
package ``embodiedsplat_old``; the working tree's ``embodiedsplat`` is the new code. The 7-Scenes
keyframes of ``bench/fusion.py`` (same synthetic perception, same seed) are decoded once, then each
round builds the whole map with the old and with the new code, alternating, timing ``add_frame`` of
the keyframes after the first ``WARMUP`` (wall; CPU of the process, all its threads; and CPU of the calling thread, the critical path when a second core is free). Load changes between rounds cancel in
the per-round ratio. At the end the two maps are compared as sets of Gaussians: rows sorted by all
their values, then compared exactly (the new code may append in another order).
Usage: ``python bench/fusion_interleaved.py --old-ref REF [--rounds 3] [--frames 1000] [--new-threads 1|2] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from embodiedsplat import MapConfig
from embodiedsplat.datasets import SevenScenesDataset, default_data_root
from embodiedsplat.keyframes import KeyframeSelector

WARMUP = 2


def old_package(ref: str, root: Path, into: Path):
    """Import the engine of git ``ref`` as ``embodiedsplat_old``."""
    tar = subprocess.run(["git", "-C", str(root), "archive", ref, "src/embodiedsplat"], check=True,
                         capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=tar, check=True)
    (into / "src" / "embodiedsplat").rename(into / "embodiedsplat_old")
    sys.path.insert(0, str(into))
    return importlib.import_module("embodiedsplat_old")


def keyframes(data: Path, frames: int, dim: int, stride: int) -> list[dict]:
    """The stream's keyframes with bench/fusion.py's synthetic perception (features drawn for every frame)."""
    ds = SevenScenesDataset(data)
    cfg = MapConfig(stride=stride)
    sel = KeyframeSelector(cfg.keyframe_distance, cfg.warmup_frames)
    gen = torch.Generator().manual_seed(0)
    out = []
    for i in range(min(frames, len(ds))):
        f = ds[i]
        ids = (torch.arange(f.height)[:, None] // 80) * 8 + torch.arange(f.width)[None, :] // 80
        feats = torch.randn(int(ids.max()) + 1, dim, generator=gen)
        key = sel.is_keyframe(f.pose)
        sel.commit(f.pose, key)
        if key:
            out.append(dict(rgb=f.rgb, depth=f.depth, K=f.intrinsics, pose=f.pose, ids=ids, feats=feats))
    return out


def build(pkg, kfs: list[dict], stride: int, threads: int | None = None):
    kw = {} if threads is None else {"threads": threads}   # (an old engine may not know the argument)
    mapper = pkg.OnlineMapper(pkg.MapConfig(stride=stride), **kw)
    wall = cpu = main = 0.0
    for n, k in enumerate(kfs):
        K = pkg.Intrinsics(k["K"].fx, k["K"].fy, k["K"].cx, k["K"].cy)
        f = pkg.Frame(k["rgb"], k["depth"], K, k["pose"]).with_perception(k["ids"], k["feats"], "synthetic")
        t, c, m = time.perf_counter(), time.process_time(), time.thread_time()
        mapper.add_frame(f)
        if n >= WARMUP:
            wall += time.perf_counter() - t
            cpu += time.process_time() - c   # all threads (the new engine uses a second one)
            main += time.thread_time() - m   # the calling thread only: the critical path on a free second core
    n = len(kfs) - WARMUP
    return mapper, n / wall, n / cpu, n / main


def rows_of(mapper) -> np.ndarray:
    """[M, 24] float64: every Gaussian's geometry and semantic caches, rows sorted (order-independent)."""
    g = mapper.gaussians()
    cols = [g.means, g.colors, g.scales, g.quats, g.opacities[:, None], g.confidence[:, None],
            g.sem_idx.double(), g.sem_w]
    a = torch.cat([c.double() for c in cols], 1).numpy()
    return a[np.lexsort(a.T[::-1])]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old-ref", required=True, help="git ref of the old engine (e.g. the merge base)")
    ap.add_argument("--data", type=Path, default=default_data_root() / "7scenes-redkitchen")
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--new-threads", type=int, choices=(1, 2), default=None,
                    help="OnlineMapper(threads=) of the new engine (default: its own default)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        old = old_package(args.old_ref, root, Path(tmp))
        new = importlib.import_module("embodiedsplat")
        kfs = keyframes(args.data, args.frames, args.dim, args.stride)
        rounds = []
        maps = {}
        print(f"{'round':<7}{'old kf/s':>10}{'new kf/s':>10}{'ratio':>8}{'old kf/cpu-s':>14}{'new kf/cpu-s':>14}{'ratio':>8}"
              f"{'old main':>10}{'new main':>10}{'ratio':>8}  load")
        for r in range(args.rounds):
            res = {}
            for name, pkg in (("old", old), ("new", new)) if r % 2 == 0 else (("new", new), ("old", old)):
                maps[name], wall, cpu, main = build(pkg, kfs, args.stride, args.new_threads if name == "new" else None)
                res[name] = (wall, cpu, main)
            row = dict(old_kf_s=res["old"][0], new_kf_s=res["new"][0], old_kf_cpu_s=res["old"][1],
                       new_kf_cpu_s=res["new"][1], old_kf_main_cpu_s=res["old"][2], new_kf_main_cpu_s=res["new"][2],
                       load=os.getloadavg()[0])
            row["ratio_wall"], row["ratio_cpu"] = row["new_kf_s"] / row["old_kf_s"], row["new_kf_cpu_s"] / row["old_kf_cpu_s"]
            row["ratio_main_cpu"] = row["new_kf_main_cpu_s"] / row["old_kf_main_cpu_s"]
            rounds.append(row)
            print(f"{r:<7}{row['old_kf_s']:>10.1f}{row['new_kf_s']:>10.1f}{row['ratio_wall']:>8.3f}"
                  f"{row['old_kf_cpu_s']:>14.1f}{row['new_kf_cpu_s']:>14.1f}{row['ratio_cpu']:>8.3f}"
                  f"{row['old_kf_main_cpu_s']:>10.1f}{row['new_kf_main_cpu_s']:>10.1f}{row['ratio_main_cpu']:>8.3f}  {row['load']:.1f}")
        a, b = rows_of(maps["old"]), rows_of(maps["new"])
        same_rows = a.shape == b.shape
        identical = bool(same_rows and np.array_equal(a, b, equal_nan=True))
        max_diff = float(np.nanmax(np.abs(a - b))) if same_rows else None
    result = dict(rounds=rounds, keyframes=len(kfs), gaussians_old=int(a.shape[0]), gaussians_new=int(b.shape[0]),
                  maps_identical_as_sets=identical, max_abs_diff_sorted_rows=max_diff, old_ref=args.old_ref,
                  new_threads=args.new_threads,
                  median_ratio_wall=float(np.median([r["ratio_wall"] for r in rounds])),
                  median_ratio_cpu=float(np.median([r["ratio_cpu"] for r in rounds])),
                  median_ratio_main_cpu=float(np.median([r["ratio_main_cpu"] for r in rounds])))
    print(f"maps: old {a.shape[0]} / new {b.shape[0]} Gaussians, identical as sets: {identical} "
          f"(max |diff| of sorted rows {max_diff})")
    print(f"median ratio new/old: wall {result['median_ratio_wall']:.3f}, CPU {result['median_ratio_cpu']:.3f}, "
          f"calling thread's CPU {result['median_ratio_main_cpu']:.3f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
