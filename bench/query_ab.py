"""Old vs new query kernels, interleaved in one process, through the public API (issue 15).

Loads ``src/embodiedsplat/kernels.py`` of ``--old-rev`` (git) beside the working tree's, builds the
paper-scale fused map of ``bench/query.py`` (float32 and compact), and times ``OnlineMapper.query``
(new text each call, also into ``out=``) and ``classify`` (20 prompts) alternately with the old and
the new kernels (``semantics.kernels`` and ``semantics.entry_similarity`` swapped per call), so
that the load of a shared machine falls on both alike. Compare the CPU ratios; wall time in this
harness is distorted by the old kernels' numba thread pool. Prints a table; ``--json`` writes it.
Usage: ``python bench/query_ab.py [--old-rev 185b2e8] [--repeats 7] [--M 3200000] [--json PATH]``
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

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


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old-rev", default="185b2e8", help="git revision of the old kernels (session 6 main)")
    add_scale_arguments(ap)
    ap.add_argument("--repeats", type=int, default=7)
    add_json_argument(ap)
    args = ap.parse_args(argv)
    tmp = tempfile.TemporaryDirectory()
    old = load_old(args.old_rev, Path(tmp.name))
    new_es = sem.entry_similarity

    def old_es(codebook, text):  # entry_similarity before session 7: torch / half_matmul_t
        t, _ = sem._as_queries(text, codebook.shape[1], codebook.device)
        if codebook.dtype == torch.float16 and codebook.device.type == "cpu":
            return old.half_matmul_t(codebook, t)
        return codebook.float() @ t.T

    def use(mod) -> None:
        sem.kernels = mod
        sem.entry_similarity = new_es if mod is new else old_es

    cb, idx, w, conf, _, _, of = fused_field(args.M, args.K, args.D, args.L)
    cq, idx8, w8, conf8, scale8, _, _ = fused_field(args.M, args.K, args.D, args.L, quantized=True)
    mapper = mapper_with_field(cb, idx, w, conf)
    compact = mapper_with_field(cq, idx8, w8, conf8, scale8, weight_dtype="uint8", codebook_dtype="float16")
    gen = torch.Generator().manual_seed(1)

    def fresh() -> torch.Tensor:
        o = int(torch.randint(0, of.shape[0], (1,), generator=gen))
        t = of[o] + 0.8 * torch.nn.functional.normalize(torch.randn(args.D, generator=gen), dim=0)
        return t / t.norm()

    classes = torch.stack([fresh() for _ in range(20)])
    out = torch.empty(args.M)
    t = fresh()
    res = {}
    for mod in (old, new):
        use(mod)
        res[mod is new] = (mapper.query(t).clone(), mapper.classify(classes), compact.query(t).clone(),
                           compact.classify(classes))
    ro, rn = res[False], res[True]
    agree = {"query_max_abs_diff": float((ro[0] - rn[0]).abs().max()),
             "query_max_abs_diff_compact": float((ro[2] - rn[2]).abs().max()),
             "label_agreement": float((ro[1][0] == rn[1][0]).float().mean()),
             "label_agreement_compact": float((ro[3][0] == rn[3][0]).float().mean()),
             "confidence_max_abs_diff": float((ro[1][1] - rn[1][1]).abs().max())}
    cases = [("api query (fresh text)", lambda: mapper.query(fresh())),
             ("api query out=", lambda: mapper.query(fresh(), out=out)),
             ("api query compact", lambda: compact.query(fresh())),
             ("classify20 api", lambda: mapper.classify(classes)),
             ("classify20 compact", lambda: compact.classify(classes))]
    runs = {(n, k): ([], []) for n, _ in cases for k in ("old", "new")}
    for _, fn in cases:
        for mod in (old, new):
            use(mod)
            fn()
    for _ in range(args.repeats):
        for n, fn in cases:
            for k, mod in (("old", old), ("new", new)):
                use(mod)
                t0, c0 = time.perf_counter(), time.process_time()
                fn()
                runs[(n, k)][0].append(1e3 * (time.perf_counter() - t0))
                runs[(n, k)][1].append(1e3 * (time.process_time() - c0))
    use(new)
    table = {}
    print(f"old kernels: {args.old_rev}; {agree}")
    print(f"{'path':26s} {'old wall':>9s} {'new wall':>9s} {'old cpu':>9s} {'new cpu':>9s}  cpu ratio")
    for n, _ in cases:
        ow, oc = map(statistics.median, runs[(n, "old")])
        nw, nc = map(statistics.median, runs[(n, "new")])
        table[n] = {"old_ms": ow, "new_ms": nw, "old_cpu_ms": oc, "new_cpu_ms": nc, "cpu_ratio": oc / nc}
        print(f"{n:26s} {ow:9.1f} {nw:9.1f} {oc:9.1f} {nc:9.1f}  {oc / nc:5.2f}x")
    results = {"old_rev": args.old_rev, "M": args.M, "paths": table, **agree, "machine": machine_info()}
    print(f"load avg {results['machine'].get('loadavg_1min')}")
    write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
