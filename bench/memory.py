"""Semantic memory of the sparse coefficient field + codebook at paper scale, and what compact storage costs.

Configurations (the map stores L-1 slots per Gaussian):

* ``float32``:         int32 ids, float32 weights, float32 codebook (the paper's storage);
* ``float16-weights``: int32 ids, float16 weights, float32 codebook;
* ``compact``:         int32 ids, float16 weights, float16 codebook;
* ``quantized``:       ``MapConfig(semantic_weight_dtype="uint8", codebook_dtype="float16")``: int16
  ids, max-scaled uint8 weights (the largest in [128, 255]), a float16 fusion scale per Gaussian
  (:mod:`embodiedsplat.quantized`), float16 codebook;
* ``quantized-int8`` / ``-int11`` / ``-int12``: the same field, ``codebook_dtype="int8"`` / ``"int11"`` /
  ``"int12"``: a packed codebook (:mod:`embodiedsplat.packed_codebook`: rotated entries, N-bit codes,
  a float32 scale per entry; its entry cosines are the engine's own, ``semantics.entry_similarity``).
  ``quantized-int11`` is the recommended configuration when memory matters (``semantic_mb``);
  ``max_abs_entry_cosine_error`` (per config) is the codebook's own error on the query texts.

The caches are those Algorithm 1 builds (``_common.fused_field``; ``--map uniform``: random ones).
``quantized`` is measured twice: the float32 map's caches quantised (``max_abs_score_error``,
``label_agreement``), and a map fused with quantised caches from its first frame on, the same
observations (``*_ingested``: rounding at every fusion); ``compact`` is ingested too (float16
weights rounded at every fusion), as the reference of what any rounding does to Algorithm 1.
Algorithm 1 is not continuous: its lines 5-6 keep the L-1 largest weights, so a rounding that
flips a near-tie keeps another entry, and that row's score moves by the share of the swapped slot
(up to ~1/6) times the cosine difference of the two entries. An ingested map is therefore reported
as: the rows whose kept entries differ from the float32 map's (``ingested_rows_other_entries``,
as multisets: a live entry the float32 row holds fewer times, or one of its entries of share
>= 1/256 lost), the max abs error over the other rows (``max_abs_score_error_ingested_same_entries``:
the rounding error proper, with the drift of earlier flips that were pruned again), the rows whose
error is over 2e-3 and the label agreement; ``max_abs_score_error_ingested`` (over all rows) is the
size of one flipped decision. ``--scale-study``: the same (float16 codebook) for narrower codes of the fusion scale U
(float32; 8-bit mantissa + exponent, 13 bits; an 8-bit log-domain code) to show what precision U needs,
and the numerics of 15-byte rows (``rows15*``: 14-bit ids, 8 row scales, float16 U; a layout the engine
does not have, the way to <= 64 MB, see docs/performance.md).
``resident_mb``: what an ``OnlineMapper``
holding the recommended map really keeps after ingest in 76,800-row frames and two ``top_k``
searches: store capacity (x1.5 growth slack) of the caches and the codebook, and the search cache
(entry index; no float32 codebook copy for a float16 codebook); ``resident.map_resident_mb`` is
``OnlineMapper.resident_bytes()`` (the same plus the geometry buffers: what ``--session-memory-mb`` caps).

For each it reports the accounting of ``embodiedsplat.memory`` next to the bytes of real tensors
of that shape and dtype, in MB = 1e6 bytes (and MiB = 2^20 bytes; the paper's "148 MB" is MiB),
and the compression ratio against a dense 768-d float32 feature per Gaussian. Then it measures the
query loss of each compact configuration against float32 on synthetic caches
(``_common.synthetic_field``): the max abs difference of codebook-query scores over ``--texts``
random unit texts, the overlap of their top-1000 Gaussians, and the agreement of 20-class labels.

Usage: ``python bench/memory.py [--json PATH] [--M 3200000 --K 8700 --D 768 --L 6]``
"""

from __future__ import annotations

import argparse
import sys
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
    synthetic_field,
    write_json,
)

from embodiedsplat import MapConfig, OnlineMapper, kernels, memory, packed_codebook, quantized, semantics  # noqa: E402
from embodiedsplat.packed_codebook import PackedCodebook  # noqa: E402

CONFIGS = {
    "float32": (torch.float32, torch.float32),
    "float16-weights": (torch.float16, torch.float32),
    "compact": (torch.float16, torch.float16),
    "quantized": (torch.uint8, torch.float16),
    "quantized-int8": (torch.uint8, "int8"),
    "quantized-int11": (torch.uint8, "int11"),
    "quantized-int12": (torch.uint8, "int12"),
}
RECOMMENDED = "quantized-int11"
FRAME_ROWS = 76_800  # Gaussians appended per keyframe (320 x 240) when resident memory is measured


def entry_cosines(codebook, texts) -> torch.Tensor:
    """[K, T] float32 cos(C_k, t): a float codebook in float32; a packed one as the engine reads it."""
    if isinstance(codebook, PackedCodebook):
        return semantics.entry_similarity(codebook, texts)
    return codebook.float() @ texts.T


def scores(idx, w, codebook, texts) -> torch.Tensor:
    """Codebook-query scores [M, T] (eq. 8): entry cosines in float32, then the sparse weighted sum."""
    return kernels.sparse_weighted_sum(idx, w, entry_cosines(codebook, texts))


def labels(idx, w, codebook, classes, temperature=100.0) -> tuple[torch.Tensor, torch.Tensor]:
    table = torch.softmax(temperature * entry_cosines(codebook, classes), dim=1)  # [K, C]
    return kernels.sparse_weighted_argmax(idx, w, table)


def packed(codebook: torch.Tensor, dtype: str) -> PackedCodebook:
    """The codebook as ``MapConfig(codebook_dtype=dtype)`` stores it ("int8" .. "int12")."""
    bits = packed_codebook.bits_of(dtype)
    return PackedCodebook(*packed_codebook.encode(codebook, bits), codebook.shape[1], bits)


def other_entries(idx_c, w_c, idx, w, min_share: float = 1 / 256) -> torch.Tensor:
    """[M] bool: rows whose Algorithm 1 kept other entries than the float32 map's (``idx``, ``w``), as
    multisets (an entry may sit in two slots), in any slot order: a live slot of the row whose id the float32
    row holds fewer times, or a slot of the float32 row of share >= ``min_share`` whose id the row holds fewer
    times (a smaller slot may round to 0, by design: it moves a score by < 1/256)."""
    live_c, live = w_c > 0, w > 0
    wf = w.float()
    big = live & (wf >= min_share * wf.sum(1, keepdim=True))
    a, b = idx_c.long(), idx.long()
    cc = ((a[:, :, None] == a[:, None, :]) & live_c[:, None, :]).sum(2)          # [M, S] copies in the row
    cf = ((a[:, :, None] == b[:, None, :]) & live[:, None, :]).sum(2)            # ... in the float32 row
    fb = ((b[:, :, None] == b[:, None, :]) & big[:, None, :]).sum(2)             # float32 big slots: copies
    fc = ((b[:, :, None] == a[:, None, :]) & live_c[:, None, :]).sum(2)          # ... in the row
    return (live_c & (cc > cf)).any(1) | (big & (fb > fc)).any(1)


def quantized_with(w: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """[M, S] float32 raw weights -> uint8 as ``quantized.quantize_weights`` with other row scales [C]."""
    import numpy as np

    from embodiedsplat import _quantized_numba

    src = np.ascontiguousarray(w.float().numpy())
    q = np.empty(src.shape, np.uint8)
    _quantized_numba._quantize_rows(src, q, np.ascontiguousarray(candidates.numpy(), np.float32))
    return torch.from_numpy(q)


def scale_codes() -> dict:
    """Narrower codes of the fusion scale U for ``--scale-study``: name -> (bits, [P] float32 U -> stored U)."""
    def mantissa8(u):                               # 8-bit mantissa, free exponent (13 bits with a 5-bit exponent)
        m, e = torch.frexp(u)
        return torch.ldexp(torch.round(m * 256) / 256, e)

    def log8(u):                                    # code 0 = 0, 1..255 = 2^(-12 + (c - 1) / 16): [2.4e-4, 15]
        c = torch.round((torch.log2(u.clamp_min(2.0 ** -12)) + 12) * 16).clamp(0, 254)
        return torch.where(u > 0, torch.exp2(c / 16 - 12), 0.0)

    return {"float32": (32, lambda u: u), "mantissa8": (13, mantissa8), "log8": (8, log8)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scale_arguments(ap)
    ap.add_argument("--texts", type=int, default=8, help="random text queries for the score comparison")
    ap.add_argument("--classes", type=int, default=20)
    ap.add_argument("--top", type=int, default=1000, help="top-k whose overlap is reported")
    ap.add_argument("--map", choices=("fused", "uniform"), default="fused", help="the caches (see the module doc)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scale-study", action="store_true",
                    help="also ingest with narrower codes of the fusion scale (module doc; ~1 min each at M=3.2M)")
    add_json_argument(ap)
    args = ap.parse_args(argv)

    ap_map = args.map
    gen = torch.Generator().manual_seed(args.seed + 1)
    if ap_map == "fused":
        codebook, idx, w, conf, _, _, obj_feat = fused_field(args.M, args.K, args.D, args.L, seed=args.seed)
        _, idx8_in, w8_in, conf8_in, scale8_in, _, _ = fused_field(args.M, args.K, args.D, args.L, seed=args.seed,
                                                                  quantized=True)
        _, idx16_in, w16_in, _, _, _, _ = fused_field(args.M, args.K, args.D, args.L, seed=args.seed, float16=True)
        pick = torch.randint(0, obj_feat.shape[0], (args.texts + args.classes,), generator=gen)
        near = obj_feat[pick] + 0.8 * torch.nn.functional.normalize(
            torch.randn((len(pick), args.D), generator=gen), dim=1)
        near = near / near.norm(dim=1, keepdim=True)          # prompts near objects of the map
        texts, classes = near[: args.texts], near[args.texts:]
    else:
        codebook, idx, w = synthetic_field(args.M, args.K, args.D, args.L, seed=args.seed)
        conf = torch.ones(args.M)
        idx8_in = w8_in = idx16_in = w16_in = None
        texts = torch.randn((args.texts, args.D), generator=gen)
        texts /= texts.norm(dim=1, keepdim=True)
        classes = torch.randn((args.classes, args.D), generator=gen)
        classes /= classes.norm(dim=1, keepdim=True)

    ref_scores = scores(idx, w, codebook, texts)  # [M, T]
    ref_top = [set(torch.topk(ref_scores[:, t], args.top).indices.tolist()) for t in range(args.texts)]
    ref_labels, ref_conf = labels(idx, w, codebook, classes)

    def measure(idx_c, w_c, book_c) -> dict:
        got = scores(idx_c, w_c, book_c, texts)
        overlap = [len(ref_top[t] & set(torch.topk(got[:, t], args.top).indices.tolist())) / args.top
                   for t in range(args.texts)]
        lab, conf_c = labels(idx_c, w_c, book_c, classes)
        row_err = (got - ref_scores).abs().amax(1)                                  # [M]
        same = ~other_entries(idx_c, w_c, idx, w)                                   # [M] the same entries kept
        return {"max_abs_score_diff": float(row_err.max()), "top_overlap_min": min(overlap),
                "top_overlap_mean": sum(overlap) / len(overlap),
                "label_agreement": float((lab == ref_labels).float().mean()),
                "max_abs_confidence_diff": float((conf_c - ref_conf).abs().max()),
                "rows_other_entries": float((~same).float().mean()),
                "max_abs_score_diff_same_entries": float(row_err[same].max()) if bool(same.any()) else 0.0,
                "rows_over_2e-3": float((row_err > 2e-3).float().mean())}

    configs = {}
    for name, (w_dtype, c_dtype) in CONFIGS.items():
        q = w_dtype == torch.uint8
        idx_c = idx.to(torch.int16) if q else idx
        w_c = quantized.quantize_weights(w) if q else w.to(w_dtype)
        is_packed = isinstance(c_dtype, str)
        book_c = packed(codebook, c_dtype) if is_packed else codebook.to(c_dtype)
        scale_bytes = 2 * args.M if q else 0           # float16 U per Gaussian
        acct = memory.memory_report(args.M, args.L, idx_c.dtype, w_c.dtype, args.K, args.D, c_dtype,
                                    scale_bytes=scale_bytes if q else None)
        real = memory.tensor_bytes(idx_c, w_c, *((book_c.codes, book_c.scale) if is_packed else (book_c,))) + scale_bytes
        configs[name] = {
            "weight_dtype": str(w_c.dtype).removeprefix("torch."),
            "codebook_dtype": str(c_dtype).removeprefix("torch."),
            "max_abs_entry_cosine_error": float((entry_cosines(book_c, texts) - codebook @ texts.T).abs().max()),
            "index_dtype": str(idx_c.dtype).removeprefix("torch."),
            "sparse_field_mb": acct["sparse_field_bytes"] / 1e6,
            "fusion_scale_mb": scale_bytes / 1e6,
            "codebook_mb": acct["codebook_bytes"] / 1e6,
            "semantic_mb": acct["semantic_bytes"] / 1e6,
            "semantic_mib": acct["semantic_bytes"] / 2**20,
            "semantic_bytes_of_real_tensors": real,
            "accounting_matches_tensors": real == acct["semantic_bytes"],
            "compression_ratio": acct["compression_ratio"],
            **measure(idx_c, w_c, book_c),
        }
        if q and idx8_in is not None:                  # fused with quantised caches from the start
            ing = measure(idx8_in, w8_in, book_c)
            configs[name].update({f"{k}_ingested": v for k, v in ing.items()})
        if name == "compact" and idx16_in is not None:  # fused with float16 weights from the start
            ing = measure(idx16_in, w16_in, book_c)
            configs[name].update({f"{k}_ingested": v for k, v in ing.items()})
        del w_c, book_c

    study = {}
    if args.scale_study and ap_map == "fused":
        base = configs["quantized"]["semantic_mb"] - configs["quantized"]["fusion_scale_mb"]   # float16 codebook
        for code, (bits, fn) in scale_codes().items():
            _, idx_s, w_s, _, _, _, _ = fused_field(args.M, args.K, args.D, args.L, seed=args.seed, quantized=True,
                                                    scale_code=fn)
            study[code] = {"bits": bits, "semantic_mb": base + args.M * bits / 8 / 1e6,
                           **measure(idx_s, w_s, codebook.half())}
            del idx_s, w_s
        # the numerics of 15-byte rows (not a layout the engine has): 14-bit ids (lossless while K <= 16,384),
        # q_1..q_4, a 3-bit index of 8 row scales in place of q_0, U as float16 without its sign bit (U >= 0)
        cand8 = torch.tensor([quantized.QUANT - k * (quantized.QUANT - 128) / 7 for k in range(8)])
        packed_mb = (args.M * 15 + args.K * args.D * 2) / 1e6
        q8 = quantized_with(w, cand8)
        study["rows15_rounded_once"] = {"bits": 15, "semantic_mb": packed_mb,
                                        **measure(torch.where(q8 > 0, idx, 0).to(torch.int16), q8, codebook.half())}
        _, idx_s, w_s, _, _, _, _ = fused_field(args.M, args.K, args.D, args.L, seed=args.seed, quantized=True,
                                                candidates=cand8.numpy())
        study["rows15"] = {"bits": 15, "semantic_mb": packed_mb, **measure(idx_s, w_s, codebook.half())}
        del idx_s, w_s, q8

    # resident: an OnlineMapper holding the recommended map, grown frame by frame, after two searches
    rec_book = configs[RECOMMENDED]["codebook_dtype"]
    rec_cfg = dict(weight_dtype="uint8", codebook_dtype=rec_book)
    mapper = OnlineMapper(MapConfig(cache_length=args.L, semantic_weight_dtype="uint8", codebook_dtype=rec_book))
    resident_src = mapper_with_field(codebook, idx.to(torch.int16), quantized.quantize_weights(w), conf,
                                     (w.sum(1) * conf).half(), **rec_cfg)
    mapper.codebook.append(codebook[:1])
    for start in range(1, args.K, 1000):               # the codebook grows by keyframes too
        mapper.codebook.append(codebook[start:start + 1000])
    src_g, src_c = resident_src.store, resident_src.sparse.caches
    for start in range(0, args.M, FRAME_ROWS):
        stop = min(args.M, start + FRAME_ROWS)
        mapper.store.append(**{n: src_g[n][start:stop] for n in src_g.fields})
        mapper.sparse.caches.append(**{n: src_c[n][start:stop] for n in src_c.fields})
    del resident_src
    mapper.revision += 1
    for _ in range(2):
        mapper.top_k(texts[0], k=100)
    caches = mapper.sparse.caches
    held = {
        "caches_mb": sum(t.numel() * t.element_size() for t in caches.data.values()) / 1e6,
        "caches_live_mb": caches.nbytes() / 1e6,
        "codebook_mb": mapper.codebook.held_nbytes() / 1e6,          # codes + scales at capacity
        "search_cache_mb": mapper.search_cache_bytes() / 1e6,
    }
    resident_mb = held["caches_mb"] + held["codebook_mb"] + held["search_cache_mb"]
    held["geometry_mb"] = mapper.store.held_nbytes() / 1e6
    held["map_resident_mb"] = mapper.resident_bytes() / 1e6      # the engine's own figure (geometry included)
    held["map_resident_matches"] = abs(held["map_resident_mb"] - resident_mb - held["geometry_mb"]) < 1e-9
    del mapper

    rec = configs[RECOMMENDED]
    results = {
        "M": args.M, "K": args.K, "D": args.D, "L": args.L,
        "map": ap_map,
        "semantic_mb": rec["semantic_mb"],
        "semantic_mb_without_fusion_scale": rec["semantic_mb"] - rec["fusion_scale_mb"],
        "resident_mb": resident_mb,
        "resident": held,
        "max_abs_score_error": rec["max_abs_score_diff"],
        "max_abs_score_error_ingested": rec.get("max_abs_score_diff_ingested"),
        "max_abs_score_error_ingested_same_entries": rec.get("max_abs_score_diff_same_entries_ingested"),
        "ingested_rows_other_entries": rec.get("rows_other_entries_ingested"),
        "ingested_rows_over_2e-3": rec.get("rows_over_2e-3_ingested"),
        "label_agreement_ingested": rec.get("label_agreement_ingested"),
        "fusion_scale_study": study,
        "compression_ratio": rec["compression_ratio"],
        "recommended": RECOMMENDED,
        "mb": "1e6 bytes",
        "dense_equivalent_mb": memory.dense_feature_bytes(args.M, args.D) / 1e6,
        "max_abs_score_diff": rec["max_abs_score_diff"],
        "top_k": args.top,
        "top_overlap_min": rec["top_overlap_min"],
        "label_agreement": rec["label_agreement"],
        "texts": args.texts,
        "classes": args.classes,
        "configs": configs,
        "paper": {"semantic_mb_as_printed": 148, "compression_ratio": 63},
        "machine": machine_info(),
    }
    print(f"semantic memory: M={args.M:,} K={args.K:,} D={args.D} L={args.L} (stored slots {args.L - 1}); "
          f"MB = 1e6 bytes; dense 768-d float32 = {results['dense_equivalent_mb']:,.1f} MB")
    print_table(
        [(n, c["weight_dtype"], c["codebook_dtype"], c["sparse_field_mb"], c["codebook_mb"], c["semantic_mb"],
          c["semantic_mib"], c["compression_ratio"], c["max_abs_score_diff"], c["top_overlap_min"],
          c["label_agreement"]) for n, c in configs.items()],
        ("config", "weights", "codebook", "field MB", "codebook MB", "total MB", "total MiB", "ratio",
         "max |dscore|", f"top-{args.top} overlap (min)", "label agree"),
    )
    ok = all(c["accounting_matches_tensors"] for c in configs.values())
    print(f"accounting == bytes of real tensors: {ok}; recommended: {RECOMMENDED} "
          f"({rec['semantic_mb']:.1f} MB, {results['semantic_mb_without_fusion_scale']:.1f} MB without the fusion "
          f"scale, {rec['compression_ratio']:.1f}x; paper: 148 MiB, 63x)")
    keys = ("max_abs_score_diff", "max_abs_score_diff_same_entries", "rows_other_entries", "rows_over_2e-3",
            "label_agreement")
    rows = [(n + sfx.replace("_", " "), *(c[k + sfx] for k in keys))
            for n, c in configs.items() for sfx in ("", "_ingested") if keys[0] + sfx in c and n != "float32"]
    names = {"rows15": "15-byte rows (8 row scales, float16 U) ingested", "rows15_rounded_once": "15-byte rows"}
    rows += [(names.get(code, f"quantized ingested, U {code} ({r['bits']} bits)") + f", {r['semantic_mb']:.1f} MB",
              *(r[k] for k in keys)) for code, r in study.items()]
    print("against the float32 map (ingested: rounded at every fusion from the first frame on):")
    print_table([(n, f"{a:.3g}", f"{b:.3g}", f"{c:.4%}", f"{d:.4%}", f"{e:.4%}") for n, a, b, c, d, e in rows],
                ("map", "max |dscore|", "same entries", "rows other entries", "rows > 2e-3", "label agree"))
    print("resident (recommended map in an OnlineMapper after ingest and two top_k): "
          + ", ".join(f"{k} {v:.1f}" for k, v in held.items() if k.endswith("_mb") and k[:3] not in ("geo", "map"))
          + f" -> {resident_mb:.1f} MB; with the geometry {held['geometry_mb']:.1f}: OnlineMapper.resident_bytes() "
          f"{held['map_resident_mb']:.1f} MB (matches: {held['map_resident_matches']})")
    write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
