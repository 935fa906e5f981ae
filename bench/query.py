"""Query latency of the sparse coefficient field: codebook-based (eq. 7-8) vs dense (eq. 4 + cosine).

Synthetic arrays at paper scale (M=3.2M Gaussians, K=8.7K codebook entries, D=768, L=6, so
S = L-1 = 5 live slots per Gaussian; see ``_common.synthetic_field``). In one run it times:

* codebook query: ``cos(t, C)`` for all K entries (one [K, D] x [D] matvec), then the sparse
  weighted sum ``kernels.sparse_weighted_sum`` over the S slots of each Gaussian: O(KD + MS);
* dense query (reference): recover each Gaussian's feature (eq. 4, renormalised weights) row by
  row into a [D] scratch (the full [M, D] float32 would be M*D*4 bytes, 9.8 GB at paper scale),
  normalise it and take the cosine with t: O(MSD), a fused numba loop (see ``dense_query``);
* classification with C=20 prompts: the per-entry table softmax(T * cos) [K, 20] then the fused
  argmax ``kernels.sparse_weighted_argmax`` (never materialises [M, 20]).

The codebook score equals the dense inner product <t, s_i> exactly (eq. 8 is linear); it equals the
cosine of the normalised s_i only where ||s_i|| = 1, so both differences are reported.

Usage: ``python bench/query.py [--json PATH] [--M 3200000 --K 8700 --D 768 --L 6] [--repeats 7]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from numba import njit, prange

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_json_argument, machine_info, print_table, synthetic_field, time_ms, write_json  # noqa: E402

from embodiedsplat import kernels  # noqa: E402


def codebook_query(idx, w, codebook, text, out=None, backend=None) -> torch.Tensor:
    """Eq. 7-8: [K] cosines of the unit codebook rows with unit ``text`` [D], then the sparse sum -> [M]."""
    entry = torch.mv(codebook, text)[:, None]  # [K, 1] float32
    return kernels.sparse_weighted_sum(idx, w, entry, out=out, backend=backend)[:, 0]


@njit(parallel=True, fastmath=True, cache=True)
def _dense_rows(idx, w, codebook, text, inner, cosine):  # pragma: no cover - numba
    """Per row: s = sum_j wn_j C[idx_j] (eq. 4) in a [D] scratch, then <t, s> and <t, s> / ||s||."""
    m, n_slots = idx.shape
    d = codebook.shape[1]
    block = 256
    for b in prange((m + block - 1) // block):
        feat = np.empty(d, dtype=np.float32)
        for i in range(b * block, min(m, (b + 1) * block)):
            total = np.float32(0.0)
            for j in range(n_slots):
                if w[i, j] > 0:
                    total += w[i, j]
            if total <= 0:
                inner[i] = 0.0
                cosine[i] = 0.0
                continue
            feat[:] = 0.0
            for j in range(n_slots):
                if w[i, j] > 0:
                    wn = w[i, j] / total
                    row = codebook[idx[i, j]]
                    for c in range(d):
                        feat[c] += wn * row[c]
            ip = np.float32(0.0)
            sq = np.float32(0.0)
            for c in range(d):
                ip += feat[c] * text[c]
                sq += feat[c] * feat[c]
            inner[i] = ip
            cosine[i] = ip / max(np.sqrt(sq), np.float32(1e-12))


def dense_query(idx, w, codebook, text) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference: recover every s_i (eq. 4, renormalised weights), then <t, s_i> and cos(t, s_i).

    A fused parallel numba loop over rows (one [D] scratch per work item instead of [M, D], which is
    9.8 GB at paper scale; fastmath vectorises the D-long loops): the fastest dense baseline we
    have on CPU (chunked torch gathers + bmm were 5-10x slower here). Returns ``(inner [M], cosine [M])``.
    """
    m = idx.shape[0]
    inner = torch.empty(m)
    cosine = torch.empty(m)
    _dense_rows(idx.numpy(), w.float().numpy(), codebook.numpy(), text.numpy(), inner.numpy(), cosine.numpy())
    return inner, cosine


def classify(idx, w, codebook, classes, temperature: float, backend=None):
    """Per-entry softmax(T cos) [K, C], then the fused sparse argmax -> (labels [M], confidence [M])."""
    table = torch.softmax(temperature * (codebook @ classes.T), dim=1)  # [K, C]
    return kernels.sparse_weighted_argmax(idx, w, table, backend=backend)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--M", type=int, default=3_200_000, help="number of Gaussians")
    ap.add_argument("--K", type=int, default=8_700, help="codebook size")
    ap.add_argument("--D", type=int, default=768, help="feature dimension")
    ap.add_argument("--L", type=int, default=6, help="cache length (L-1 live slots)")
    ap.add_argument("--classes", type=int, default=20)
    ap.add_argument("--temperature", type=float, default=100.0)
    ap.add_argument("--repeats", type=int, default=7, help="timed runs of the fast paths (median)")
    ap.add_argument("--dense-repeats", type=int, default=2, help="timed runs of the dense path")
    ap.add_argument("--seed", type=int, default=0)
    add_json_argument(ap)
    args = ap.parse_args(argv)

    codebook, idx, w = synthetic_field(args.M, args.K, args.D, args.L, seed=args.seed)
    w16 = w.half()
    gen = torch.Generator().manual_seed(args.seed + 1)
    text = torch.randn(args.D, generator=gen)
    text /= text.norm()
    classes = torch.randn((args.classes, args.D), generator=gen)
    classes /= classes.norm(dim=1, keepdim=True)
    out = torch.empty((args.M, 1))

    r = args.repeats
    t_entry = time_ms(lambda: torch.mv(codebook, text), r)
    entry = torch.mv(codebook, text)[:, None]
    t_sum = time_ms(lambda: kernels.sparse_weighted_sum(idx, w, entry, out=out), r)
    t_cb = time_ms(lambda: codebook_query(idx, w, codebook, text, out=out), r)
    t_cb16 = time_ms(lambda: codebook_query(idx, w16, codebook, text, out=out), r)
    t_cls = time_ms(lambda: classify(idx, w, codebook, classes, args.temperature), r)
    t_cls16 = time_ms(lambda: classify(idx, w16, codebook, classes, args.temperature), r)
    t_torch = time_ms(lambda: codebook_query(idx, w, codebook, text, backend="torch"), min(r, 3))
    dense_query(idx[:1024], w[:1024], codebook, text)  # JIT warm-up on a slice: a full run takes seconds
    t_dense = time_ms(lambda: dense_query(idx, w, codebook, text), args.dense_repeats, warmup=0)

    score = codebook_query(idx, w, codebook, text).clone()
    inner, cosine = dense_query(idx, w, codebook, text)
    diff_inner = float((score - inner).abs().max())
    diff_cos = float((score - cosine).abs().max())
    labels, _ = classify(idx, w, codebook, classes, args.temperature)
    n_check = min(args.M, 200_000)
    ref_labels, _ = classify(idx[:n_check], w[:n_check], codebook, classes, args.temperature, backend="torch")
    agree = float((labels[:n_check] == ref_labels).float().mean())

    codebook_ms, dense_ms = t_cb["median_ms"], t_dense["median_ms"]
    results = {
        "M": args.M, "K": args.K, "D": args.D, "L": args.L,
        "codebook_ms": codebook_ms,
        "dense_ms": dense_ms,
        "speedup": dense_ms / codebook_ms,
        "classify20_ms": t_cls["median_ms"],
        "classes": args.classes,
        "max_abs_diff": diff_inner,
        "max_abs_diff_cosine": diff_cos,
        "entry_cos_ms": t_entry["median_ms"],
        "sparse_sum_ms": t_sum["median_ms"],
        "codebook_ms_f16_weights": t_cb16["median_ms"],
        "classify20_ms_f16_weights": t_cls16["median_ms"],
        "codebook_ms_torch_backend": t_torch["median_ms"],
        "classify_label_agreement_vs_torch": agree,
        "timings": {
            "entry_cos": t_entry, "sparse_sum": t_sum, "codebook": t_cb, "codebook_f16w": t_cb16,
            "classify": t_cls, "classify_f16w": t_cls16, "codebook_torch": t_torch, "dense": t_dense,
        },
        "machine": machine_info(),
    }
    print(f"query benchmark: M={args.M:,} K={args.K:,} D={args.D} L={args.L} (S={args.L - 1} slots), "
          f"load avg {results['machine'].get('loadavg_1min')}")
    rows = [
        ("codebook query (cos(t,C) + sparse sum, numba)", codebook_ms, t_cb["min_ms"], t_cb["cpu_median_ms"]),
        ("  of which cos(t, C) [K,D]x[D]", t_entry["median_ms"], t_entry["min_ms"], t_entry["cpu_median_ms"]),
        ("  of which sparse weighted sum", t_sum["median_ms"], t_sum["min_ms"], t_sum["cpu_median_ms"]),
        ("codebook query, float16 weights", t_cb16["median_ms"], t_cb16["min_ms"], t_cb16["cpu_median_ms"]),
        ("codebook query, torch back end", t_torch["median_ms"], t_torch["min_ms"], t_torch["cpu_median_ms"]),
        ("dense query (recover eq. 4 + cosine, fused numba)", dense_ms, t_dense["min_ms"],
         t_dense["cpu_median_ms"]),
        (f"classify {args.classes} classes (table + fused argmax)", t_cls["median_ms"], t_cls["min_ms"],
         t_cls["cpu_median_ms"]),
        (f"classify {args.classes}, float16 weights", t_cls16["median_ms"], t_cls16["min_ms"],
         t_cls16["cpu_median_ms"]),
    ]
    print_table(rows, ("path", "median ms", "min ms", "cpu ms"))
    print(f"speedup dense/codebook: {results['speedup']:.1f}x")
    print(f"max |codebook - dense <t, s>|: {diff_inner:.3g}   max |codebook - dense cos|: {diff_cos:.3g} "
          f"(eq. 8 approximates the cosine; equal where ||s|| = 1)")
    print(f"classify labels agree with the torch back end on {n_check:,} rows: {agree:.4%}")
    write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
