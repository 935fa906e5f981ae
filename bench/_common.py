"""Shared helpers of the benchmarks in bench/: timing, machine description, table printing, JSON.

Import from a script in bench/ with ``from _common import ...`` (a script's own folder is on
``sys.path`` when it runs as ``python bench/<name>.py``).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np
import torch


def load_old(rev: str, folder: Path, module: str = "kernels"):
    """The engine module ``module`` (e.g. "kernels", "_quantized_numba") of git revision ``rev``, as
    ``embodiedsplat.<module>_old`` (old vs new kernels interleaved in one process: bench/query_ab.py,
    bench/classify_ab.py, bench/quant_fusion_ab.py); written to ``folder``. Its relative imports resolve
    to the working tree's package."""
    root = Path(__file__).resolve().parents[1]
    src = subprocess.run(["git", "show", f"{rev}:src/embodiedsplat/{module}.py"], cwd=root, check=True,
                         capture_output=True, text=True).stdout
    path = folder / f"{module}_old.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(f"embodiedsplat.{module}_old", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[f"embodiedsplat.{module}_old"] = mod
    spec.loader.exec_module(mod)
    return mod


def scene_gravity(root: Path) -> list[float] | None:
    """The scene's gravity direction (world coordinates) from ``root/gravity-direction.txt``; None without it."""
    path = Path(root) / "gravity-direction.txt"
    return np.loadtxt(path).tolist() if path.is_file() else None


def add_scale_arguments(parser: argparse.ArgumentParser) -> None:
    """``--M --K --D --L``: the map's size, paper scale by default (3.2M Gaussians, an 8.7K-entry codebook
    of 768-d CLIP features, caches of 6 slots)."""
    parser.add_argument("--M", type=int, default=3_200_000, help="number of Gaussians")
    parser.add_argument("--K", type=int, default=8_700, help="codebook size")
    parser.add_argument("--D", type=int, default=768, help="feature dimension")
    parser.add_argument("--L", type=int, default=6, help="cache length (L-1 live slots)")


def add_json_argument(parser: argparse.ArgumentParser) -> None:
    """The ``--json PATH`` option every benchmark takes."""
    parser.add_argument("--json", type=Path, default=None, help="also write the results as JSON to PATH")


def time_ms(fn: Callable[[], object], repeats: int, warmup: int = 1) -> dict:
    """Run ``fn`` ``warmup`` times untimed (JIT compilation, caches), then ``repeats`` times.

    Returns ``{"median_ms", "min_ms", "cpu_median_ms", "cpu_min_ms", "runs"}``: wall-clock milliseconds and the
    process CPU time per run (all threads; on a loaded machine it tells work from waiting).
    CUDA work is synchronised before each clock read.
    """
    sync = torch.cuda.synchronize if torch.cuda.is_available() else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    wall, cpu = [], []
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        sync()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return {
        "median_ms": statistics.median(wall),
        "min_ms": min(wall),
        "cpu_median_ms": statistics.median(cpu),
        "cpu_min_ms": min(cpu),
        "runs": len(wall),
    }


def machine_info() -> dict:
    """What the numbers were measured on, including how loaded the machine was."""
    info = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }
    try:
        import numba

        info["numba"] = numba.__version__
        # numba.get_num_threads() starts numba's OpenMP pool, which sets this thread's OpenMP
        # count (shared with torch's libgomp) to every core: put torch's count back, or every
        # bench that set --threads before calling this would time with all cores.
        torch_threads = torch.get_num_threads()
        info["numba_threads"] = numba.get_num_threads()
        torch.set_num_threads(torch_threads)
    except ImportError:
        info["numba"] = None
    if hasattr(os, "getloadavg"):
        info["loadavg_1min"] = round(os.getloadavg()[0], 2)
    return info


def print_table(rows: Iterable[Sequence[object]], headers: Sequence[str]) -> None:
    """Print a plain left-aligned text table (floats with 3 significant decimals)."""

    def fmt(v: object) -> str:
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1e-2 and v != 0 else f"{v:,.2f}"
        return str(v)

    body = [[fmt(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in body)) if body else len(h) for i, h in enumerate(headers)]
    line = "  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True))
    print(line)
    print("  ".join("-" * w for w in widths))
    for r in body:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)))


def write_json(path: Path | None, results: dict) -> None:
    """Write ``results`` (plus nothing else) to ``path`` when given; creates parent folders."""
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2, sort_keys=False) + "\n")
    print(f"wrote {path}")


def synthetic_field(m: int, k: int, d: int, cache_length: int, seed: int = 0):
    """Synthetic map semantics shaped like Algorithm 1's output, for benchmarks.

    Returns ``codebook [K, D] float32`` (random unit rows), ``idx [M, L-1] int32`` and
    ``w [M, L-1] float32``: per Gaussian, ``n`` live slots (2% have none, 60% all L-1, the rest
    uniform in 1..L-2) with random ids in [0, K) and positive raw weights sorted descending;
    dead slots have weight 0 and id 0 (the zeroed tail slot of Algorithm 1).
    """
    s = cache_length - 1
    gen = torch.Generator().manual_seed(seed)
    codebook = torch.randn((k, d), generator=gen)
    codebook /= codebook.norm(dim=1, keepdim=True)
    u = torch.rand(m, generator=gen)
    n_live = torch.randint(1, max(s, 2), (m,), generator=gen, dtype=torch.int64).clamp_max(s)
    n_live = torch.where(u < 0.62, torch.full_like(n_live, s), n_live)
    n_live = torch.where(u < 0.02, torch.zeros_like(n_live), n_live)
    w = torch.rand((m, s), generator=gen).add_(1e-3).sort(dim=1, descending=True).values
    live = torch.arange(s)[None, :] < n_live[:, None]
    w = torch.where(live, w * 3.0, 0.0)  # raw accumulated confidences, not renormalised
    idx = torch.where(live, torch.randint(0, k, (m, s), generator=gen, dtype=torch.int32), 0).to(torch.int32)
    return codebook, idx.contiguous(), w.contiguous()


def fused_field(m: int, k: int, d: int, cache_length: int, rounds: int = 8, seed: int = 0, quantized: bool = False,
                float16: bool = False, scale_code=None, candidates=None):
    """A map's semantics as Algorithm 1 builds them: objects seen from several keyframes, fused.

    ``k`` codebook entries are the instance features of ``k // 29`` objects seen in ~29 keyframes
    each (unit rows at cosine ~0.8 to their object's feature). Each of the ``m`` Gaussians belongs
    to one object; it is appended with one observation and then fused in ``rounds`` rounds, each
    seeing 60% of the Gaussians: 75% with an instance of their object, 5% of another object (mask
    boundaries), 20% without instance; local confidences uniform in [0.05, 1]. Fusion is the
    engine's own Algorithm 1 kernel (float32, or the quantised one with ``quantized``).

    ``float16``: float32 Algorithm 1 on weights stored as float16, rounded at every fusion (what a
    ``semantic_weight_dtype="float16"`` map does). ``scale_code`` (with ``quantized``, a study of the
    fusion scale's precision): a function [P] float32 U -> [P] float32, the value a narrower code of U
    would store, applied to every U written (None: the engine's float16 ``sem_scale``, bit for bit).
    ``candidates`` (with ``quantized``): [C] float32 row scales the rounding tries in place of the engine's
    32 (``quantized.CANDIDATES``), U stored as float16 unless ``scale_code`` says otherwise.

    Returns ``(codebook [K, D] float32, idx [M, S] int32 (int16 when quantized), w [M, S] float32
    (uint8), confidence [M] float32 (omega_g after eq. 2b), scale [M] float16 (float32 with
    ``scale_code``) or None, objects,
    object_features [n_obj, D])``.
    """
    import numpy as np

    from embodiedsplat import _fields_numba, _quantized_numba

    s = cache_length - 1
    if quantized and candidates is not None and scale_code is None:
        scale_code = lambda u: u.half().float()                           # noqa: E731 - the engine's float16 U
    cand = _quantized_numba._CANDIDATES if candidates is None else np.ascontiguousarray(candidates, np.float32)
    gen = torch.Generator().manual_seed(seed)
    n_obj = max(1, k // 29)
    obj_feat = torch.nn.functional.normalize(torch.randn((n_obj, d), generator=gen), dim=1)
    owner = torch.arange(k) % n_obj                                      # entry -> object
    noise = torch.nn.functional.normalize(torch.randn((k, d), generator=gen), dim=1)
    codebook = torch.nn.functional.normalize(obj_feat[owner] + 0.75 * noise, dim=1)
    per_obj = torch.bincount(owner, minlength=n_obj)                     # entries per object

    def entry_of(objs: torch.Tensor) -> torch.Tensor:                   # a random keyframe's entry of each object
        pick = (torch.rand(objs.shape[0], generator=gen) * per_obj[objs]).long()
        return objs + n_obj * pick

    obj = torch.randint(0, n_obj, (m,), generator=gen)
    conf = 0.05 + 0.95 * torch.rand(m, generator=gen)
    first = torch.where(torch.rand(m, generator=gen) < 0.9, entry_of(obj), -1)
    idx = torch.zeros((m, s), dtype=torch.int16 if quantized else torch.int32)
    idx[:, 0] = first.clamp_min(0).to(idx.dtype)
    if quantized:
        w = torch.zeros((m, s), dtype=torch.uint8)
        w[:, 0] = torch.where(first >= 0, 255, 0).to(torch.uint8)
        scale = torch.where(first >= 0, conf * conf, 0.0).half()
        if scale_code is not None:
            u_code = scale_code(torch.where(first >= 0, conf * conf, 0.0))          # [M] float32
    else:
        w = torch.zeros((m, s), dtype=torch.float32)
        w[:, 0] = torch.where(first >= 0, conf, 0.0)
        if float16:
            w = w.half().float()
        scale = None
    for _ in range(rounds):
        gi = torch.nonzero(torch.rand(m, generator=gen) < 0.6).squeeze(1)
        p = gi.shape[0]
        u = torch.rand(p, generator=gen)
        other = torch.randint(0, n_obj, (p,), generator=gen)
        entry = torch.where(u < 0.75, entry_of(obj[gi]), torch.where(u < 0.8, entry_of(other), -1)).contiguous()
        wl = (0.05 + 0.95 * torch.rand(p, generator=gen)).contiguous()
        wg = conf[gi].contiguous()
        if quantized and scale_code is not None:                         # U kept as the code stores it
            u_rows = u_code.index_select(0, gi).numpy().copy()
            _quantized_numba._update_quantized(gi.numpy(), entry.numpy(), wl.numpy(), wg.numpy(), u_rows, idx.numpy(),
                                               w.numpy(), cand)
            u_code[gi] = scale_code(torch.from_numpy(u_rows))
        elif quantized:
            _quantized_numba.update_quantized_numba(idx, w, scale, gi, entry, wl, wg)
        else:
            _fields_numba.update_caches_numba(idx, w, gi, entry, wl, wg)
            if float16:
                w[gi] = w[gi].half().float()                                 # stored as float16
        conf[gi] = wl + wg                                                   # eq. 2b
    if quantized and scale_code is not None:
        scale = u_code
    return codebook, idx, w, conf, scale, obj, obj_feat


def mapper_with_field(codebook, idx, w, conf, scale=None, weight_dtype: str = "float32",
                      codebook_dtype: str = "float32", seed: int = 0, device: str = "cpu"):
    """An ``OnlineMapper`` holding these semantics (and random geometry), as the engine would after
    ingest: the benchmarks time its public calls."""
    from embodiedsplat import MapConfig, OnlineMapper

    m, s = idx.shape
    mapper = OnlineMapper(MapConfig(cache_length=s + 1, semantic_weight_dtype=weight_dtype, codebook_dtype=codebook_dtype,
                                    device=device))
    mapper.codebook.append(codebook.to(device))
    gen = torch.Generator().manual_seed(seed)
    quats = torch.nn.functional.normalize(torch.randn((m, 4), generator=gen), dim=1)
    geo = {"means": torch.rand((m, 3), generator=gen) * 8, "colors": torch.rand((m, 3), generator=gen),
           "scales": torch.full((m, 3), 0.01), "quats": quats, "opacities": torch.full((m,), 0.9), "confidence": conf}
    mapper.store.append(**{k: v.to(device) for k, v in geo.items()})
    caches = {"sem_idx": idx.to(mapper.sparse.sem_idx.dtype).to(device), "sem_w": w.to(device)}
    if scale is not None:
        caches["sem_scale"] = scale.to(device)
    mapper.sparse.caches.append(**caches)
    mapper.revision += 1
    return mapper
