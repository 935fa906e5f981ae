"""Classify (the default feature-softmax rule, 20 prompts) old vs new kernels, interleaved in one process.

Loads ``src/embodiedsplat/kernels.py`` of ``--old-rev`` (git) beside the working tree's, builds the
paper-scale fused map of ``bench/query.py`` (M=3.2M, K=8.7K, D=768, L=6; float32 weights) and times,
alternating old and new on every repeat so that the load of a shared machine falls on both alike:

* ``OnlineMapper.classify`` (the public call; ``semantics.kernels`` swapped per call): ``classify20_ms``;
* its pieces: the [K, 20] entry cosines (``semantics.entry_similarity``, the same code in both) and the
  fused kernel alone (``kernels.sparse_softmax_max`` on that table);
* the kernel with the outputs' allocation excluded is not separable: the call allocates [M] int64 + [M]
  float32 (38 MB, first-touch page faults inside the kernel threads);
* where the new kernels have it (session 9), the same fused kernel on the float32 table
  (``quantize=False``; the default quantises a table past 256 KiB to int16, see ``kernels.sparse_softmax_max``).

Checks on ``--check-rows`` rows: labels old == new, labels == the first argmax of
``kernels.sparse_weighted_sum``'s float32 scores (the engine's tie rule), and the confidences' largest
distance to two float64 references: the softmax of the float32 scores computed in float64 (the
kernel's own exp / sum error) and the softmax of scores summed in float64 from the same [K, 20] table,
with the largest |ln conf - ln p64| beside the bound the new kernels state for an int16 table
(``T * kernels.quantization_bound + 1.1e-4``).
Prints a table (wall and process CPU medians, CPU ratios); ``--json`` writes it.
Usage: ``python bench/classify_ab.py [--old-rev 7992d17] [--repeats 7] [--M 3200000] [--threads N] [--json PATH]``
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numba
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    add_json_argument,
    add_scale_arguments,
    fused_field,
    load_old,
    machine_info,
    mapper_with_field,
    write_json,
)

import embodiedsplat.semantics as sem  # noqa: E402
from embodiedsplat import kernels as new  # noqa: E402


def references(idx, w, table, temperature: float, labels, conf) -> dict:
    """Labels against the float32 scores' first argmax; confidences against two float64 softmaxes."""
    s32 = new.sparse_weighted_sum(idx, w, table)                                        # [R, Q] float32
    live = (w.float() > 0).any(1)
    first = (s32 == s32.max(1, keepdim=True).values).float().argmax(1)
    p32 = torch.softmax(temperature * s32.double(), 1).max(1).values                     # float32 scores, float64 softmax
    wd = torch.where(w.double() > 0, w.double(), 0.0)
    s64 = (wd[:, :, None] * table.double()[idx.long()]).sum(1) / wd.sum(1, keepdim=True).clamp_min(1e-300)
    p64 = torch.softmax(temperature * s64, 1).max(1).values
    c = conf.double()
    bound = new.quantization_bound(table, idx.shape[1])
    return {"labels_equal_tie_rule": bool(torch.equal(labels[live], first[live])),
            "dead_rows_ok": bool((labels[~live] == -1).all() and (conf[~live] == 0).all()),
            "conf_max_abs_err_vs_f32_scores": float((c - p32)[live].abs().max()),
            "conf_max_abs_err_vs_f64_scores": float((c - p64)[live].abs().max()),
            "conf_max_log_err_vs_f64_scores": float((c[live].log() - p64[live].log()).abs().max()),
            "int16_log_bound": None if bound is None else temperature * bound + 1.1e-4}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old-rev", default="7992d17", help="git revision of the old kernels (session 8 main)")
    add_scale_arguments(ap)
    ap.add_argument("--classes", type=int, default=20)
    ap.add_argument("--temperature", type=float, default=100.0)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--check-rows", type=int, default=400_000)
    ap.add_argument("--threads", type=int, default=None,
                    help="numba threads for the kernels (default: numba's; 1 = CPU per row without the split)")
    add_json_argument(ap)
    args = ap.parse_args(argv)
    if args.threads is not None:
        numba.set_num_threads(args.threads)
    tmp = tempfile.TemporaryDirectory()
    old = load_old(args.old_rev, Path(tmp.name))

    cb, idx, w, conf, _, _, of = fused_field(args.M, args.K, args.D, args.L)
    mapper = mapper_with_field(cb, idx, w, conf)
    gen = torch.Generator().manual_seed(1)

    def fresh() -> torch.Tensor:
        o = int(torch.randint(0, of.shape[0], (1,), generator=gen))
        t = of[o] + 0.8 * torch.nn.functional.normalize(torch.randn(args.D, generator=gen), dim=0)
        return t / t.norm()

    classes = torch.stack([fresh() for _ in range(args.classes)])
    temp = args.temperature
    entry = sem.entry_similarity(cb, classes)                                          # [K, C]
    si, sw = mapper.field_2d.sem_idx, mapper.field_2d.sem_w

    res = {}
    for mod in (old, new):
        sem.kernels = mod
        res[mod is new] = mapper.classify(classes, temperature=temp)
    sem.kernels = new
    (lo, co), (ln, cn) = res[False], res[True]
    n = min(args.check_rows, args.M)
    checks = {"labels_old_equal_new": bool(torch.equal(lo, ln)),
              "conf_max_abs_diff_old_new": float((co - cn).abs().max()),
              "new": references(si[:n], sw[:n], entry, temp, ln[:n], cn[:n]),
              "old": references(si[:n], sw[:n], entry, temp, lo[:n], co[:n])}

    def api(mod):
        def run():
            sem.kernels = mod
            mapper.classify(classes, temperature=temp)
        return run

    cases = [("classify20 api", api(old), api(new)),
             ("fused kernel", lambda: old.sparse_softmax_max(si, sw, entry, temp),
              lambda: new.sparse_softmax_max(si, sw, entry, temp)),
             ("fused kernel, f32 table", lambda: old.sparse_softmax_max(si, sw, entry, temp),
              lambda: new.sparse_softmax_max(si, sw, entry, temp, quantize=False)),
             ("entry cosines [K, 20]", lambda: sem.entry_similarity(cb, classes),
              lambda: sem.entry_similarity(cb, classes))]
    runs = {(c[0], k): ([], []) for c in cases for k in ("old", "new")}
    for _, fo, fn in cases:
        fo(), fn()
    for _ in range(args.repeats):
        for name, fo, fn in cases:
            for k, fn_ in (("old", fo), ("new", fn)):
                t0, c0 = time.perf_counter(), time.process_time()
                fn_()
                runs[(name, k)][0].append(1e3 * (time.perf_counter() - t0))
                runs[(name, k)][1].append(1e3 * (time.process_time() - c0))
    sem.kernels = new
    table = {}
    print(f"old kernels: {args.old_rev}; M={args.M:,} K={args.K:,} classes={args.classes}")
    print(f"{'path':24s} {'old wall':>9s} {'new wall':>9s} {'old cpu':>9s} {'new cpu':>9s}  cpu ratio  wall ratio")
    for name, _, _ in cases:
        ow, oc = map(statistics.median, runs[(name, "old")])
        nw, nc = map(statistics.median, runs[(name, "new")])
        table[name] = {"old_ms": ow, "new_ms": nw, "old_cpu_ms": oc, "new_cpu_ms": nc, "cpu_ratio": oc / nc,
                       "wall_ratio": ow / nw, "old_runs_ms": runs[(name, "old")][0], "new_runs_ms": runs[(name, "new")][0]}
        print(f"{name:24s} {ow:9.1f} {nw:9.1f} {oc:9.1f} {nc:9.1f}  {oc / nc:8.2f}x {ow / nw:9.2f}x")
    print(f"checks on {n:,} rows: {checks}")
    results = {"old_rev": args.old_rev, "M": args.M, "K": args.K, "classes": args.classes, "paths": table,
               "threads": numba.get_num_threads(),
               "classify20_ms": table["classify20 api"]["new_ms"], "classify20_ms_old": table["classify20 api"]["old_ms"],
               "checks": checks, "machine": machine_info()}
    print(f"load avg {results['machine'].get('loadavg_1min')}")
    write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
