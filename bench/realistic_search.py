"""CPU of one query batch's search on the realistic map (the engine's part of ``query_p99_ms_realistic``).

    python bench/realistic_search.py [--map F] [--batch 15] [--repeats 4] [--torch-threads 2] [--stages] [--json F]

The map is the one ``bench/service.py``'s realistic row queries: the 7-Scenes stream replayed twice
(1.39M Gaussians, K = 8,064, 512-d), built once through an in-process service and cached in ``--map``
(a torch file of the query arrays and the instance features sent). Each repeat searches a fresh batch of
``--batch`` embeddings near the map's features (``top_k`` 5000, as a query with region boxes asks), as
the service's batcher does (``embodiedsplat.search.search``); the process CPU and the wall time are
reported, with the kernel-only pass (``kernels.sparse_weighted_sum_select`` on one thread) beside them.
``--torch-threads`` 2 is what a server's request thread has (a new thread gets OpenMP's default).
``--stages`` adds, at k = 5000 (a query with boxes) and k = 10 (without), the CPU of each stage of one
search on one thread (eq. 7 table, threshold sample, thresholds, the scoring kernel, ranking, centres) and
what bounds any entry-index pruning: the fraction of the rows holding an entry hot for each column alone
(what a per-column pruned pass would score) and for the whole batch (what the union pass scores).
The script reads only the engine's public search API, so an older tree can be timed with the same map:
``PYTHONPATH=OLD/src python bench/realistic_search.py --map F`` (interleave the two for a ratio).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np
import torch


def build_map(path: Path) -> None:
    """The realistic row's map (bench/service.py: kitchen_replay(range(2))), query arrays saved to ``path``."""
    sys.path.insert(0, str(Path(__file__).parent))
    import service as svc_bench
    from embodiedsplat_client import Client

    rng = np.random.default_rng(1)
    feats: list = []
    with tempfile.TemporaryDirectory() as tmp, svc_bench._server(tmp, True, device="cpu") as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session()
        s.stream(svc_bench.kitchen_replay(range(2), 512, rng, features=feats), max_in_flight=16)
        session = svc.manager.get(s.id)
        with session.lock:
            g = session.mapper.gaussians()
            torch.save({"means": g.means.clone(), "sem_idx": g.sem_idx.clone(), "sem_w": g.sem_w.clone(),
                        "codebook": g.codebook.clone(), "features": torch.from_numpy(np.asarray(feats))}, path)


def stages(g, emb: torch.Tensor, k: int) -> dict:
    """CPU ms of each stage of ``search(g, emb, k)`` on one thread (3 searches, the mean), and the rows an
    entry index would leave per column and for the batch (fractions of M, at the search's own thresholds)."""
    import numba

    from embodiedsplat import semantics
    from embodiedsplat.search import select, topk
    from embodiedsplat.search.entry_index import EntryIndex

    spent: dict = {}
    wrapped = [(semantics, "entry_similarity"), (topk, "_sample_scores"), (topk, "thresholds"),
               (topk.kernels, "sparse_weighted_sum_select"), (select.RowSelector, "feed_selected"),
               (select.RowSelector, "result"), (topk, "_centres")]
    saved = [(obj, name, getattr(obj, name)) for obj, name in wrapped]

    def timed(name, f):
        def run(*a, **kw):
            t = time.process_time()
            try:
                return f(*a, **kw)
            finally:
                spent[name] = spent.get(name, 0.0) + (time.process_time() - t) * 1e3
        return run

    numba.set_num_threads(1)
    topk.search(g, emb, k, workers=1)                            # warm
    for obj, name, f in saved:
        setattr(obj, name, timed(name, f))
    try:
        t = time.process_time()
        for _ in range(3):
            topk.search(g, emb, k, workers=1)
        total = (time.process_time() - t) * 1e3 / 3
    finally:
        for obj, name, f in saved:
            setattr(obj, name, f)
    out = {"search_cpu_ms": round(total, 2)} | {n: round(v / 3, 2) for n, v in spent.items()}
    out["sample_scores_ms"] = out.pop("_sample_scores", None)   # the sample's kernel call is inside it
    if out.get("sparse_weighted_sum_select") is not None and out["sample_scores_ms"] is not None:
        out["scoring_kernel_ms"] = round(out.pop("sparse_weighted_sum_select") - out["sample_scores_ms"], 2)
    entry = semantics.entry_similarity(g.codebook, emb)
    m = int(g.sem_idx.shape[0])
    step = select.sample_step(m)
    thr = select.thresholds(topk._sample_scores(g, entry, m, step), step, k, int(emb.shape[0]))
    index = EntryIndex.build(g.sem_idx, g.sem_w, int(g.codebook.shape[0]))
    e = entry.numpy()
    per = [len(index.candidates(np.ascontiguousarray(e[:, [c]]), thr[[c]], limit=m)) / m for c in range(e.shape[1])]
    out |= {"k": k, "rows_hot_per_column_median": round(float(np.median(per)), 4),
            "rows_hot_per_column_sum": round(float(np.sum(per)), 4),
            "rows_hot_union": round(len(index.candidates(e, thr, limit=m)) / m, 4)}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", type=Path, default=Path(tempfile.gettempdir()) / "embodiedsplat-realistic-map.pt")
    p.add_argument("--batch", type=int, default=15, help="query embeddings per search (the realistic row's p50: 15)")
    p.add_argument("--repeats", type=int, default=4)
    p.add_argument("--torch-threads", type=int, default=2)
    p.add_argument("--stages", action="store_true", help="CPU per search stage and the entry-index pruning bound")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    if not args.map.exists():
        build_map(args.map)
    from embodiedsplat import kernels, semantics
    from embodiedsplat.search import search

    d = torch.load(args.map)
    g = types.SimpleNamespace(features=None, sem_idx=d["sem_idx"], sem_w=d["sem_w"], codebook=d["codebook"],
                              means=d["means"])
    feats = d["features"].numpy()
    rng = np.random.default_rng(1)
    torch.set_num_threads(args.torch_threads)

    def batch(q: int) -> torch.Tensor:   # near the map's own instance features, as the service row's queries
        pick = feats[rng.integers(0, len(feats), q)]
        return torch.from_numpy((pick + 0.5 * rng.standard_normal(pick.shape) / np.sqrt(pick.shape[1])).astype(np.float32))

    search(g, batch(args.batch), 5000)   # compile / warm
    rows = []
    for _ in range(args.repeats):
        e = batch(args.batch)
        t, tw = time.process_time(), time.perf_counter()
        res = search(g, e, 5000)
        rows.append({"cpu_ms": round((time.process_time() - t) * 1e3, 1), "wall_ms": round((time.perf_counter() - tw) * 1e3, 1),
                     "torch_threads_after": torch.get_num_threads(), **res.timings_ms})
        torch.set_num_threads(args.torch_threads)
    import numba

    numba.set_num_threads(1)
    entry = semantics.entry_similarity(g.codebook, batch(args.batch))
    thr = torch.full((args.batch,), 0.3)
    kernels.sparse_weighted_sum_select(g.sem_idx[:100], g.sem_w[:100], entry, thr)
    t = time.process_time()
    kernels.sparse_weighted_sum_select(g.sem_idx, g.sem_w, entry, thr)
    kernel_ms = (time.process_time() - t) * 1e3
    out = {"gaussians": int(g.sem_idx.shape[0]), "codebook_size": int(g.codebook.shape[0]), "batch": args.batch,
           "engine": str(Path(kernels.__file__).parents[2]), "torch_threads": args.torch_threads,
           "loadavg_1min": round(os.getloadavg()[0], 2),
           "search_cpu_ms_median": float(np.median([r["cpu_ms"] for r in rows])),
           "search_wall_ms_median": float(np.median([r["wall_ms"] for r in rows])),
           "kernel_one_thread_ms": round(kernel_ms, 1),
           "kernel_ns_per_row": round(kernel_ms * 1e6 / g.sem_idx.shape[0], 1), "repeats": rows}
    if args.stages:
        out["stages"] = {str(k): stages(g, batch(args.batch), k) for k in (5000, 10)}
    print(json.dumps({k: v for k, v in out.items() if k != "repeats"}))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
