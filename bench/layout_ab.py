"""The service's semantic storage layouts through the public API: float32 (the default) vs compact
(``--codebook-dtype int11 --semantic-weight-dtype uint8``), interleaved in one process.

Builds the paper-scale fused map of ``bench/query.py`` (M=3.2M, K=8.7K, D=768, L=6) twice, as a session of
each layout would hold it after ingest: float32 Algorithm 1 with a float32 codebook, and the quantised
Algorithm 1 (uint8 weights rounded at every fusion, int16 ids, float16 U) with the codebook packed to
11-bit codes (``_common.fused_field(quantized=True)`` + ``mapper_with_field(codebook_dtype="int11")``).
Then, alternating the two maps on every repeat so that the load of a shared machine falls on both alike, it
times ``OnlineMapper.query`` on a fresh text (``api_ms``), ``top_k(k=1000)`` (the service's search:
``topk_ms``) and ``classify`` with 20 prompts (``classify20_ms``): medians of wall and process CPU time.

Answers, compact against float32 on the same texts: the largest score difference of ``query``, the overlap of
the top-1000 rows, the 20-class label agreement. Semantic bytes are ``stats()["memory"]["semantic_bytes"]``,
what the service reports as ``semantic_memory_bytes``; ``resident_mb`` is ``resident_bytes()`` (buffers,
search cache). Usage: ``python bench/layout_ab.py [--repeats 5] [--M 3200000] [--json PATH]``
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    add_json_argument,
    add_scale_arguments,
    fused_field,
    machine_info,
    mapper_with_field,
    print_table,
    write_json,
)

LAYOUTS = {"float32": {"weight_dtype": "float32", "codebook_dtype": "float32"},
           "compact": {"weight_dtype": "uint8", "codebook_dtype": "int11"}}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scale_arguments(ap)
    ap.add_argument("--classes", type=int, default=20)
    ap.add_argument("--texts", type=int, default=8, help="texts of the answer comparison")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of each call per layout (median)")
    ap.add_argument("--seed", type=int, default=0)
    add_json_argument(ap)
    args = ap.parse_args(argv)

    codebook, idx, w, conf, _, _, obj_feat = fused_field(args.M, args.K, args.D, args.L, seed=args.seed)
    cq, idx8, w8, conf8, scale8, _, _ = fused_field(args.M, args.K, args.D, args.L, seed=args.seed, quantized=True)
    maps = {"float32": mapper_with_field(codebook, idx, w, conf, **LAYOUTS["float32"]),
            "compact": mapper_with_field(cq, idx8, w8, conf8, scale8, **LAYOUTS["compact"])}
    del idx, w, idx8, w8
    gen = torch.Generator().manual_seed(args.seed + 1)

    def fresh_text() -> torch.Tensor:  # [D] near one object's feature, a new one every call
        o = int(torch.randint(0, obj_feat.shape[0], (1,), generator=gen))
        t = obj_feat[o] + 0.8 * torch.nn.functional.normalize(torch.randn(args.D, generator=gen), dim=0)
        return t / t.norm()

    classes = torch.stack([fresh_text() for _ in range(args.classes)])
    calls = {"api": lambda m, t: m.query(t), "topk": lambda m, t: m.top_k(t, k=1000),
             "classify20": lambda m, t: m.classify(classes)}
    for m in maps.values():   # compile, and build each map's entry index (the 2nd search builds it)
        for fn in calls.values():
            fn(m, fresh_text())
        m.top_k(fresh_text(), k=1000)
    wall = {(c, n): [] for c in calls for n in maps}
    cpu = {(c, n): [] for c in calls for n in maps}
    for r in range(args.repeats):
        for c, fn in calls.items():
            t = fresh_text()
            order = list(maps) if r % 2 == 0 else list(maps)[::-1]   # alternate who goes first
            for n in order:
                t0, c0 = time.perf_counter(), time.process_time()
                fn(maps[n], t)
                wall[(c, n)].append((time.perf_counter() - t0) * 1e3)
                cpu[(c, n)].append((time.process_time() - c0) * 1e3)
    med = {k: statistics.median(v) for k, v in wall.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu.items()}

    texts = torch.stack([fresh_text() for _ in range(args.texts)])
    s32, s8 = maps["float32"].query(texts), maps["compact"].query(texts)
    max_err = float((s32 - s8).abs().max())
    a, b = maps["float32"].top_k(texts, k=1000), maps["compact"].top_k(texts, k=1000)
    overlap = min(len(set(a.rows[q].tolist()) & set(b.rows[q].tolist())) / 1000 for q in range(args.texts))
    la, _ = maps["float32"].classify(classes)
    lb, _ = maps["compact"].classify(classes)
    agree = float((la == lb).float().mean())
    mem = {n: m.stats()["memory"] for n, m in maps.items()}

    results = {"M": args.M, "K": args.K, "D": args.D, "L": args.L, "repeats": args.repeats,
               "layouts": LAYOUTS,
               "semantic_mb": {n: mem[n]["semantic_bytes"] / 1e6 for n in maps},
               "resident_mb": {n: m.resident_bytes() / 1e6 for n, m in maps.items()},
               "max_abs_score_error": max_err, "top1000_overlap_min": overlap, "label_agreement": agree,
               "machine": machine_info()}
    for c in calls:
        for n in maps:
            results[f"{c}_ms_{n}"] = med[(c, n)]
            results[f"{c}_cpu_ms_{n}"] = med_cpu[(c, n)]
        results[f"{c}_cpu_ratio"] = med_cpu[(c, "compact")] / med_cpu[(c, "float32")]
    print(f"layouts A/B: M={args.M:,} K={args.K:,} D={args.D} L={args.L}, {args.repeats} alternated repeats, "
          f"load avg {results['machine'].get('loadavg_1min')}")
    print_table([(c, med[(c, "float32")], med[(c, "compact")], med_cpu[(c, "float32")], med_cpu[(c, "compact")],
                  results[f"{c}_cpu_ratio"]) for c in calls],
                ("call", "float32 ms", "compact ms", "float32 cpu", "compact cpu", "cpu ratio"))
    print(f"semantic MB: float32 {results['semantic_mb']['float32']:.1f}, compact {results['semantic_mb']['compact']:.1f}; "
          f"resident MB {results['resident_mb']['float32']:.1f} / {results['resident_mb']['compact']:.1f}")
    print(f"compact vs float32: max |score| diff {max_err:.3g}, top-1000 overlap >= {overlap:.4f}, "
          f"20-class labels agree {agree:.4%}")
    write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
