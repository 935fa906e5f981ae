"""A/B of the fused score-and-threshold kernel (``kernels.sparse_weighted_sum_select``), one thread.

Old and new code alternate in one process (the old tree's ``kernels`` module is loaded under another
package name), so the load of a shared machine falls on both alike. Each figure is the min over
``--repeats`` of one whole-map call, in ns per row, for each batch width Q; the outputs of the two
trees are compared (same entries, values and n_pos, bit for bit).

    python bench/select_ab.py --map /tmp/embodiedsplat-realistic-map.pt --old /tmp/kernel-old/src/embodiedsplat

Tables: ``random`` (uniform [0, 1) [K, Q], thresholds ``--threshold``: 0.3 keeps most entries), or
``entry`` (cosines of the codebook to Q texts near the map's instance features, as
``bench/realistic_search.py``; thresholds from the search's own threshold rule at k = 5,000, so ~0.6% of
the entries are kept). ``--rows index`` scores only the entry index's candidate rows (``row_ids``: the
pruned path a small batch takes), ``--rows sample`` the search's threshold sample (every entry kept).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import tempfile
import time
import types
from pathlib import Path

# the old tree's kernels compile under another module name: their numba cache lives apart, so that it
# neither breaks nor is broken by that tree's own cache
os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(tempfile.gettempdir(), "embodiedsplat-select-ab-cache"))

import numpy as np  # noqa: E402
import torch  # noqa: E402


def load_kernels(tree: Path | None):
    """``kernels`` of the source package at ``tree`` (None: the one on the path)."""
    if tree is None:
        from embodiedsplat import kernels
        return kernels
    name = "embodiedsplat_ab_old"
    pkg = types.ModuleType(name)
    pkg.__path__ = [str(tree)]
    sys.modules[name] = pkg
    return importlib.import_module(f"{name}.kernels")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", type=Path, default=Path("/tmp/embodiedsplat-realistic-map.pt"))
    p.add_argument("--old", type=Path, default=None, help="the old tree's src/embodiedsplat (None: new only)")
    p.add_argument("--q", type=int, nargs="+", default=[2, 8, 16, 32])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--table", choices=("random", "entry"), default="random")
    p.add_argument("--threshold", type=float, default=0.3)
    p.add_argument("--rows", choices=("all", "index", "sample"), default="all",
                   help="all rows; the entry index's candidate rows for the thresholds (the pruned path of a "
                        "small batch: ns per listed row); the search's threshold sample (every row kept)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    import numba

    numba.set_num_threads(1)
    torch.set_num_threads(1)
    new = load_kernels(None)
    old = load_kernels(args.old) if args.old else None
    d = torch.load(args.map)
    idx, w = d["sem_idx"], d["sem_w"]
    m, k = int(idx.shape[0]), int(d["codebook"].shape[0])
    rng = np.random.default_rng(0)
    rows, index = [], None
    for q in args.q:
        if args.table == "random":
            table = torch.from_numpy(rng.random((k, q), dtype=np.float32))
            thr = torch.full((q,), args.threshold)
        else:
            from embodiedsplat import semantics
            from embodiedsplat.search import select
            feats = d["features"].numpy()
            pick = feats[rng.integers(0, len(feats), q)]
            noise = 0.5 * rng.standard_normal(pick.shape) / np.sqrt(pick.shape[1])
            emb = torch.from_numpy((pick + noise).astype(np.float32))
            table = semantics.entry_similarity(d["codebook"], emb)
            step = select.sample_step(m)
            sample = new.sparse_weighted_sum(idx[::step], w[::step], table).numpy()
            thr = torch.from_numpy(select.thresholds(sample, step, 5000, q))
        kw, n_rows = {}, m
        if args.rows == "index":
            from embodiedsplat.search.entry_index import EntryIndex
            index = index or EntryIndex.build(idx, w, k)
            kw["row_ids"] = torch.from_numpy(index.candidates(table.numpy(), thr.numpy(), limit=m))
        elif args.rows == "sample":
            from embodiedsplat.search import select
            kw["row_ids"] = torch.arange(0, m, select.sample_step(m))
            thr = torch.full((q,), float("-inf"))
            kw["capacity"] = len(kw["row_ids"]) * q
        if "row_ids" in kw:
            n_rows = int(kw["row_ids"].shape[0])
        variants = [("new", new)] + ([("old", old)] if old else [])
        best = {n: float("inf") for n, _ in variants}
        outs = {}
        for n, kern in variants:   # compile / warm
            outs[n] = kern.sparse_weighted_sum_select(idx, w, table, thr, **kw)
        for _ in range(args.repeats):
            for n, kern in variants:
                t = time.perf_counter()
                kern.sparse_weighted_sum_select(idx, w, table, thr, **kw)
                best[n] = min(best[n], time.perf_counter() - t)
        row = {"q": q, "rows": n_rows, "entries": int(outs["new"][0].shape[0])}
        row |= {f"{n}_ns_per_row": round(best[n] * 1e9 / n_rows, 2) for n in best}
        if old:
            row["old_over_new"] = round(best["old"] / best["new"], 3)
            row["same_bits"] = all(torch.equal(a, b) for a, b in zip(outs["new"], outs["old"], strict=True))
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = {"gaussians": m, "codebook_size": k, "table": args.table, "rows": args.rows, "loadavg": os.getloadavg(),
           "results": rows}
    print(json.dumps({"loadavg": out["loadavg"]}))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
