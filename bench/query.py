"""Query latency of the sparse coefficient field: codebook-based (eq. 7-8) vs dense (eq. 4 + cosine).

A map at paper scale (M=3.2M Gaussians, K=8.7K codebook entries, D=768, L=6, so S = L-1 = 5
slots per Gaussian). ``--map fused`` (default): the caches Algorithm 1 builds when objects are seen
from many keyframes (``_common.fused_field``: multi-slot caches of one object's entries, fused by
the engine's own kernel); ``--map uniform``: the older random caches (``_common.synthetic_field``).
In one run it times:

* the public call, as a user meets it: ``OnlineMapper.query`` on a new text embedding every
  repeat, the [M] result allocated by the call (``api_ms``), the same into a reused ``out=``
  buffer (``api_out_ms``), ``OnlineMapper.top_k(k=1000)`` (``api_topk_ms``), and ``query`` on the
  compact map (uint8 weights, float16 codebook: ``api_ms_compact``);
* the paper's dense baseline (Tab. "cosine similarity"): the cosine of t with a stored D-dim unit
  feature per Gaussian, O(MD) (``dense_omd_ms``). An [M, D] float32 table is 9.8 GB at paper
  scale, so a ``--dense-rows`` block (805 MB at 262,144 rows, far beyond the caches) is streamed
  ceil(M / rows) times: the pass reads M x D x 4 bytes from memory, as a full table would;

* the kernel-only codebook query (``kernel_ms`` = ``codebook_ms``): ``cos(t, C)`` for all K entries (one [K, D] x [D]
  product, ``semantics.entry_similarity``: ``entry_cos_ms``; by torch.mv: ``entry_cos_ms_torch``; for the 20 classes:
  ``entry_cos20_ms`` / ``entry_cos20_ms_torch``), then the sparse
  weighted sum ``kernels.sparse_weighted_sum`` over the S slots of each Gaussian: O(KD + MS);
* the recover-then-cosine baseline (``dense_ms``): recover each Gaussian's feature (eq. 4, renormalised weights) row by
  row into a [D] scratch (the full [M, D] float32 would be M*D*4 bytes, 9.8 GB at paper scale),
  normalise it and take the cosine with t: O(MSD), a fused numba loop (see ``dense_query``);
* classification with C=20 prompts through ``OnlineMapper.classify`` (``classify20_ms``; compact
  map: ``classify20_ms_compact``), the default rule (feature-softmax): the fused
  ``kernels.sparse_softmax_max`` (never materialises [M, 20]); beside it the same rule
  materialised ([M, 20] scores, softmax, max: ``classify20_ms_materialised``, how it ran before)
  and the entry-softmax kernel (table softmax(T * cos) [K, 20] + ``kernels.sparse_weighted_argmax``:
  ``classify20_ms_kernel``).

The codebook score equals the dense inner product <t, s_i> exactly (eq. 8 is linear); it equals the
cosine of the normalised s_i only where ||s_i|| = 1, so both differences are reported.

Ratios (``speedup_omd`` = dense_omd_ms / api_ms, ``speedup`` = dense_ms / codebook_ms) come from
one run; ``*_cpu_ms`` and ``speedup_omd_cpu`` are the same by process CPU time (all threads), which
a loaded machine distorts less than wall time. Usage: ``python bench/query.py [--json PATH] [--M 3200000 --K 8700 --D 768 --L 6]
[--map fused|uniform] [--repeats 7]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from numba import njit, prange

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    add_json_argument,
    add_scale_arguments,
    fused_field,
    machine_info,
    mapper_with_field,
    print_table,
    synthetic_field,
    time_ms,
    write_json,
)

from embodiedsplat import kernels, semantics  # noqa: E402


def codebook_query(idx, w, codebook, text, out=None, backend=None) -> torch.Tensor:
    """Eq. 7-8: [K] cosines of the unit codebook rows with unit ``text`` [D] (the engine's
    ``semantics.entry_similarity``), then the sparse sum -> [M]."""
    entry = semantics.entry_similarity(codebook, text)  # [K, 1] float32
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


def classify_materialised(idx, w, codebook, classes, temperature: float):
    """The default rule (feature-softmax) as it ran before the fused kernel: [M, C] scores, softmax, max."""
    scores = kernels.sparse_weighted_sum(idx, w, codebook @ classes.T)  # [M, C]
    live = (w > 0).any(1)
    conf, labels = (torch.softmax(temperature * scores, dim=1) * live[:, None]).max(1)
    return torch.where(live, labels, -1), conf


def dense_omd(features: torch.Tensor, text: torch.Tensor, m: int, out: torch.Tensor) -> torch.Tensor:
    """The paper's dense query: cos(t, f_i) of every Gaussian's stored unit feature, O(MD).

    ``features`` [R, D] float32 unit rows stand for rows ``i mod R`` of the [M, D] table (see the
    module doc); ``out`` [M] float32."""
    r = features.shape[0]
    for start in range(0, m, r):
        stop = min(m, start + r)
        torch.mv(features[: stop - start], text, out=out[start:stop])
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scale_arguments(ap)
    ap.add_argument("--map", choices=("fused", "uniform"), default="fused", help="the caches (see the module doc)")
    ap.add_argument("--classes", type=int, default=20)
    ap.add_argument("--temperature", type=float, default=100.0)
    ap.add_argument("--repeats", type=int, default=7, help="timed runs of the fast paths (median)")
    ap.add_argument("--dense-repeats", type=int, default=2, help="timed runs of the dense paths")
    ap.add_argument("--dense-rows", type=int, default=262_144, help="rows of the stored dense feature block")
    ap.add_argument("--seed", type=int, default=0)
    add_json_argument(ap)
    args = ap.parse_args(argv)

    gen = torch.Generator().manual_seed(args.seed + 1)
    if args.map == "fused":
        codebook, idx, w, conf, _, obj, obj_feat = fused_field(args.M, args.K, args.D, args.L, seed=args.seed)
        cq, idx8, w8, conf8, scale8, _, _ = fused_field(args.M, args.K, args.D, args.L, seed=args.seed, quantized=True)
    else:
        codebook, idx, w = synthetic_field(args.M, args.K, args.D, args.L, seed=args.seed)
        conf = torch.ones(args.M)
        obj_feat = codebook[:64]
        from embodiedsplat import quantized as _q
        idx8, w8, cq = idx.to(torch.int16), _q.quantize_weights(w), codebook
        scale8 = (w.sum(1) * conf).half()

    def fresh_text() -> torch.Tensor:  # [D] a new query every call: near one object's feature
        o = int(torch.randint(0, obj_feat.shape[0], (1,), generator=gen))
        t = obj_feat[o] + 0.8 * torch.nn.functional.normalize(torch.randn(args.D, generator=gen), dim=0)
        return t / t.norm()

    w16 = w.half()
    text = fresh_text()
    classes = torch.stack([fresh_text() for _ in range(args.classes)])
    out = torch.empty((args.M, 1))
    mapper = mapper_with_field(codebook, idx, w, conf)
    compact = mapper_with_field(cq, idx8, w8, conf8, scale8, weight_dtype="uint8", codebook_dtype="float16")
    out_m = torch.empty(args.M)

    r = args.repeats
    t_api = time_ms(lambda: mapper.query(fresh_text()), r)
    t_api_out = time_ms(lambda: mapper.query(fresh_text(), out=out_m), r)
    t_api_c = time_ms(lambda: compact.query(fresh_text()), r)
    t_topk = time_ms(lambda: mapper.top_k(fresh_text(), k=1000), r, warmup=2)   # the 2nd search builds the index
    t_cls_api = time_ms(lambda: mapper.classify(classes), r)
    t_cls_c = time_ms(lambda: compact.classify(classes), r)
    t_cls_mat = time_ms(lambda: classify_materialised(idx, w, codebook, classes, args.temperature), min(r, 3))
    t_entry = time_ms(lambda: semantics.entry_similarity(codebook, text), r)
    t_entry_torch = time_ms(lambda: torch.mv(codebook, text), r)
    t_entry20 = time_ms(lambda: semantics.entry_similarity(codebook, classes), r)
    t_entry20_torch = time_ms(lambda: codebook @ classes.T, r)
    entry = semantics.entry_similarity(codebook, text)
    t_sum = time_ms(lambda: kernels.sparse_weighted_sum(idx, w, entry, out=out), r)
    t_cb = time_ms(lambda: codebook_query(idx, w, codebook, text, out=out), r)
    t_cb16 = time_ms(lambda: codebook_query(idx, w16, codebook, text, out=out), r)
    t_cb8 = time_ms(lambda: kernels.sparse_weighted_sum(idx8, w8, entry, out=out), r)
    t_cls = time_ms(lambda: classify(idx, w, codebook, classes, args.temperature), r)
    t_cls16 = time_ms(lambda: classify(idx, w16, codebook, classes, args.temperature), r)
    t_torch = time_ms(lambda: codebook_query(idx, w, codebook, text, backend="torch"), min(r, 3))
    feats = torch.nn.functional.normalize(torch.randn((min(args.dense_rows, args.M), args.D), generator=gen), dim=1)
    dense_out = torch.empty(args.M)
    t_omd = time_ms(lambda: dense_omd(feats, fresh_text(), args.M, dense_out), args.dense_repeats)
    del feats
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

    codebook_ms, dense_ms, api_ms = t_cb["median_ms"], t_dense["median_ms"], t_api["median_ms"]
    results = {
        "M": args.M, "K": args.K, "D": args.D, "L": args.L, "map": args.map,
        "api_ms": api_ms,
        "api_out_ms": t_api_out["median_ms"],
        "api_ms_compact": t_api_c["median_ms"],
        "api_topk_ms": t_topk["median_ms"],
        "kernel_ms": codebook_ms,
        "dense_omd_ms": t_omd["median_ms"],
        "speedup_omd": t_omd["median_ms"] / api_ms,
        "speedup_omd_kernel": t_omd["median_ms"] / codebook_ms,
        "api_cpu_ms": t_api["cpu_median_ms"],
        "dense_omd_cpu_ms": t_omd["cpu_median_ms"],
        "speedup_omd_cpu": t_omd["cpu_median_ms"] / t_api["cpu_median_ms"],
        "classify20_cpu_ms": t_cls_api["cpu_median_ms"],
        "codebook_ms": codebook_ms,
        "dense_ms": dense_ms,
        "speedup": dense_ms / codebook_ms,
        "classify20_ms": t_cls_api["median_ms"],
        "classify20_ms_compact": t_cls_c["median_ms"],
        "classify20_ms_materialised": t_cls_mat["median_ms"],
        "classify20_ms_kernel": t_cls["median_ms"],
        "classes": args.classes,
        "max_abs_diff": diff_inner,
        "max_abs_diff_cosine": diff_cos,
        "entry_cos_ms": t_entry["median_ms"],
        "entry_cos_ms_torch": t_entry_torch["median_ms"],
        "entry_cos20_ms": t_entry20["median_ms"],
        "entry_cos20_ms_torch": t_entry20_torch["median_ms"],
        "sparse_sum_ms": t_sum["median_ms"],
        "sparse_sum_ms_uint8": t_cb8["median_ms"],
        "codebook_ms_f16_weights": t_cb16["median_ms"],
        "classify20_ms_f16_weights": t_cls16["median_ms"],
        "codebook_ms_torch_backend": t_torch["median_ms"],
        "classify_label_agreement_vs_torch": agree,
        "mean_live_slots": float((w > 0).sum(1).float().mean()),
        "timings": {
            "api": t_api, "api_out": t_api_out, "api_compact": t_api_c, "api_topk": t_topk, "classify_api": t_cls_api,
            "classify_compact": t_cls_c, "classify_materialised": t_cls_mat,
            "entry_cos": t_entry, "entry_cos_torch": t_entry_torch, "entry_cos20": t_entry20,
            "entry_cos20_torch": t_entry20_torch, "sparse_sum": t_sum, "sparse_sum_uint8": t_cb8,
            "codebook": t_cb, "codebook_f16w": t_cb16, "classify": t_cls, "classify_f16w": t_cls16,
            "codebook_torch": t_torch, "dense_omd": t_omd, "dense": t_dense,
        },
        "machine": machine_info(),
    }
    print(f"query benchmark: M={args.M:,} K={args.K:,} D={args.D} L={args.L} (S={args.L - 1} slots), {args.map} map "
          f"({results['mean_live_slots']:.2f} live slots per Gaussian), load avg {results['machine'].get('loadavg_1min')}")
    rows = [
        ("OnlineMapper.query, new text each call (api_ms)", t_api),
        ("  the same into a reused out= buffer", t_api_out),
        ("  compact map (uint8 weights, float16 codebook)", t_api_c),
        ("OnlineMapper.top_k(k=1000), new text each call", t_topk),
        ("kernel: cos(t,C) + sparse sum into out= (kernel_ms)", t_cb),
        ("  of which cos(t, C) [K,D]x[D] (kernels.entry_cosines)", t_entry),
        ("    the same by torch.mv", t_entry_torch),
        ("  of which sparse weighted sum", t_sum),
        ("  sparse weighted sum, uint8 weights + int16 ids", t_cb8),
        ("codebook query, float16 weights", t_cb16),
        ("codebook query, torch back end", t_torch),
        ("dense O(MD): cosine with stored D-dim features", t_omd),
        ("dense: recover eq. 4 + cosine, fused numba", t_dense),
        (f"OnlineMapper.classify, {args.classes} classes", t_cls_api),
        ("  compact map", t_cls_c),
        ("  materialised [M, 20] scores + softmax + max (before)", t_cls_mat),
        ("  of which the [K, 20] cosines (kernels.entry_cosines)", t_entry20),
        ("    the same by torch (MKL)", t_entry20_torch),
        ("  entry-softmax kernel only (table + fused argmax)", t_cls),
        ("  kernel only, float16 weights", t_cls16),
    ]
    print_table([(name, t["median_ms"], t["min_ms"], t["cpu_median_ms"]) for name, t in rows],
                ("path", "median ms", "min ms", "cpu ms"))
    print(f"speedup dense O(MD) / public query: {results['speedup_omd']:.1f}x wall, "
          f"{results['speedup_omd_cpu']:.1f}x CPU   "
          f"recover-then-cosine / kernel: {results['speedup']:.1f}x")
    print(f"max |codebook - dense <t, s>|: {diff_inner:.3g}   max |codebook - dense cos|: {diff_cos:.3g} "
          f"(eq. 8 approximates the cosine; equal where ||s|| = 1)")
    print(f"classify labels agree with the torch back end on {n_check:,} rows: {agree:.4%}")
    write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
