"""How much of a map the engine's inverted entry index lets a search skip, and what it saves.

    python bench/query_index.py [--frames 40] [--json out.json]

``embodiedsplat.search.score_and_select`` (the CPU pass of ``OnlineMapper.top_k`` and of POST .../query:
best rows per query for top-k and region boxes, k = 5000) with and without the :class:`EntryIndex`, on two maps:

* ``scene``: a labelled synthetic room (``embodiedsplat.synthetic``, 19 NYU40 classes) mapped by the
  engine from the simulated perception (cache length 6, float16 weights), queried with class prompts;
  a Gaussian's cache holds entries of one object seen from several views.
* ``bench-service``: the map of ``bench/service.py`` (far-apart keyframes, 16 random instance features
  each, so every Gaussian holds one entry; ~1.07M Gaussians), queried with random embeddings.

For batches of 1, 4 and 16 queries it reports the fraction of rows scored and the median time of the
call on each path (the answers are identical: see tests/test_search_index.py).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import types
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from _common import add_json_argument, machine_info, print_table, time_ms, write_json  # noqa: E402

from embodiedsplat import MapConfig, OnlineMapper  # noqa: E402
from embodiedsplat.datasets import ScanNetDataset  # noqa: E402
from embodiedsplat.evaluation import class_subset, prompts  # noqa: E402
from embodiedsplat.search import BOX_MAX_POINTS, EntryIndex, score_and_select  # noqa: E402
from embodiedsplat.synthetic import SceneSpec, generate_scene  # noqa: E402
from embodiedsplat.synthetic.perception import Faults, SimulatedPerception  # noqa: E402


def scene_map(frames: int):
    """(GaussianView, [C, D] class prompt embeddings) of a synthetic labelled room."""
    with tempfile.TemporaryDirectory() as tmp:
        g = generate_scene(Path(tmp) / "scene", SceneSpec(seed=0, n_frames=frames))
        perception = SimulatedPerception(g.root, Faults(), seed=0, device="cpu")
        mapper = OnlineMapper(MapConfig(semantic_weight_dtype="float16"))
        for f in ScanNetDataset(g.root):
            mapper.add_frame(perception.process(f))
        _, names = class_subset(19)
        return mapper.gaussians(), perception.encode_text(prompts(names)).float()


def service_map(rng):
    """The bench/service.py map as arrays: 14 keyframes x 76,800 Gaussians, one entry each."""
    frames, per, inst, dim = 14, 320 * 240, 16, 512
    m = frames * per
    yy, xx = np.mgrid[0:240, 0:320]
    local = ((yy // 60) * 4 + xx // 80).reshape(-1)                   # 16 instances per keyframe
    idx = np.zeros((m, 5), np.int32)
    idx[:, 0] = (np.arange(frames)[:, None] * inst + local[None, :]).reshape(-1)
    w = np.zeros((m, 5), np.float16)
    w[:, 0] = 1.0
    cb = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((frames * inst, dim)).astype(np.float32)),
                                       dim=-1).half()
    g = types.SimpleNamespace(features=None, sem_idx=torch.from_numpy(idx), sem_w=torch.from_numpy(w), codebook=cb,
                              means=torch.zeros(m, 3))
    queries = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((16, dim)).astype(np.float32)), dim=-1)
    return g, queries


def measure(name: str, g, queries: torch.Tensor, repeats: int) -> list[dict]:
    index = EntryIndex.build(g.sem_idx, g.sem_w, g.codebook.shape[0])
    codebook = g.codebook.float()
    build = time_ms(lambda: EntryIndex.build(g.sem_idx, g.sem_w, g.codebook.shape[0]), 3)
    rows = []
    m = int(g.sem_idx.shape[0])
    for q in (1, 4, 16):
        emb = queries[:q] if q <= len(queries) else queries.repeat(-(-q // len(queries)), 1)[:q]
        emb = emb.expand(2, -1) if q == 1 else emb                    # the batcher scores one query twice
        scored = score_and_select(g, emb, BOX_MAX_POINTS, index=index, codebook=codebook, return_scored=True)[4]
        on = time_ms(lambda e=emb: score_and_select(g, e, BOX_MAX_POINTS, index=index, codebook=codebook), repeats)
        off = time_ms(lambda e=emb: score_and_select(g, e, BOX_MAX_POINTS, codebook=codebook), repeats)
        rows.append({"map": name, "gaussians": m, "codebook": int(g.codebook.shape[0]), "queries": q,
                     "rows_scored_fraction": scored / m, "index_ms": on["median_ms"], "full_ms": off["median_ms"],
                     "speedup": off["median_ms"] / on["median_ms"], "index_build_ms": build["median_ms"],
                     "index_mb": (index.rows.nbytes + index.offsets.nbytes) / 2**20 if index else 0.0})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=40, help="frames of the synthetic room")
    ap.add_argument("--repeats", type=int, default=7)
    add_json_argument(ap)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # as the server (--torch-threads 1)
    rows = measure("scene", *scene_map(args.frames), args.repeats)
    rows += measure("bench-service", *service_map(np.random.default_rng(0)), args.repeats)
    print_table([(r["map"], r["gaussians"], r["codebook"], r["queries"], f"{100 * r['rows_scored_fraction']:.1f}%",
                  f"{r['index_ms']:.1f}", f"{r['full_ms']:.1f}", f"{r['speedup']:.2f}x", f"{r['index_build_ms']:.1f}",
                  f"{r['index_mb']:.1f}") for r in rows],
                ["map", "M", "K", "queries", "rows scored", "index ms", "full ms", "speedup", "build ms", "index MB"])
    write_json(args.json, {"machine": machine_info(), "k": BOX_MAX_POINTS, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
