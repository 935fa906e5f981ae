"""Semantic memory of the sparse coefficient field + codebook at paper scale, and what compact storage costs.

Configurations (indices are int32 throughout; the map stores L-1 live slots per Gaussian):

* ``float32``:         float32 weights, float32 codebook (the paper's storage);
* ``float16-weights``: float16 weights, float32 codebook;
* ``compact``:         float16 weights, float16 codebook (recommended when memory matters).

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
from _common import add_json_argument, machine_info, print_table, synthetic_field, write_json  # noqa: E402

from embodiedsplat import kernels, memory  # noqa: E402

CONFIGS = {
    "float32": (torch.float32, torch.float32),
    "float16-weights": (torch.float16, torch.float32),
    "compact": (torch.float16, torch.float16),
}
RECOMMENDED = "compact"


def scores(idx, w, codebook, texts) -> torch.Tensor:
    """Codebook-query scores [M, T] (eq. 8): entry cosines in float32, then the sparse weighted sum."""
    entry = codebook.float() @ texts.T  # [K, T] float32
    return kernels.sparse_weighted_sum(idx, w, entry)


def labels(idx, w, codebook, classes, temperature=100.0) -> tuple[torch.Tensor, torch.Tensor]:
    table = torch.softmax(temperature * (codebook.float() @ classes.T), dim=1)  # [K, C]
    return kernels.sparse_weighted_argmax(idx, w, table)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--M", type=int, default=3_200_000)
    ap.add_argument("--K", type=int, default=8_700)
    ap.add_argument("--D", type=int, default=768)
    ap.add_argument("--L", type=int, default=6)
    ap.add_argument("--texts", type=int, default=8, help="random text queries for the score comparison")
    ap.add_argument("--classes", type=int, default=20)
    ap.add_argument("--top", type=int, default=1000, help="top-k whose overlap is reported")
    ap.add_argument("--seed", type=int, default=0)
    add_json_argument(ap)
    args = ap.parse_args(argv)

    codebook, idx, w = synthetic_field(args.M, args.K, args.D, args.L, seed=args.seed)
    gen = torch.Generator().manual_seed(args.seed + 1)
    texts = torch.randn((args.texts, args.D), generator=gen)
    texts /= texts.norm(dim=1, keepdim=True)
    classes = torch.randn((args.classes, args.D), generator=gen)
    classes /= classes.norm(dim=1, keepdim=True)

    ref_scores = scores(idx, w, codebook, texts)  # [M, T]
    ref_top = [set(torch.topk(ref_scores[:, t], args.top).indices.tolist()) for t in range(args.texts)]
    ref_labels, ref_conf = labels(idx, w, codebook, classes)

    configs = {}
    for name, (w_dtype, c_dtype) in CONFIGS.items():
        w_c, book_c = w.to(w_dtype), codebook.to(c_dtype)
        acct = memory.memory_report(args.M, args.L, idx.dtype, w_dtype, args.K, args.D, c_dtype)
        real = memory.tensor_bytes(idx, w_c, book_c)
        got = scores(idx, w_c, book_c, texts)
        overlap = [len(ref_top[t] & set(torch.topk(got[:, t], args.top).indices.tolist())) / args.top
                   for t in range(args.texts)]
        lab, conf = labels(idx, w_c, book_c, classes)
        configs[name] = {
            "weight_dtype": str(w_dtype).removeprefix("torch."),
            "codebook_dtype": str(c_dtype).removeprefix("torch."),
            "index_dtype": "int32",
            "sparse_field_mb": acct["sparse_field_bytes"] / 1e6,
            "codebook_mb": acct["codebook_bytes"] / 1e6,
            "semantic_mb": acct["semantic_bytes"] / 1e6,
            "semantic_mib": acct["semantic_bytes"] / 2**20,
            "semantic_bytes_of_real_tensors": real,
            "accounting_matches_tensors": real == acct["semantic_bytes"],
            "compression_ratio": acct["compression_ratio"],
            "max_abs_score_diff": float((got - ref_scores).abs().max()),
            "top_overlap_min": min(overlap),
            "top_overlap_mean": sum(overlap) / len(overlap),
            "label_agreement": float((lab == ref_labels).float().mean()),
            "max_abs_confidence_diff": float((conf - ref_conf).abs().max()),
        }
        del got, w_c, book_c

    rec = configs[RECOMMENDED]
    results = {
        "M": args.M, "K": args.K, "D": args.D, "L": args.L,
        "semantic_mb": rec["semantic_mb"],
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
          f"({rec['semantic_mb']:.1f} MB, {rec['compression_ratio']:.1f}x; paper: 148 MiB, 63x)")
    write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
