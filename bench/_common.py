"""Shared helpers of the benchmarks in bench/: timing, machine description, table printing, JSON.

Import from a script in bench/ with ``from _common import ...`` (a script's own folder is on
``sys.path`` when it runs as ``python bench/<name>.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import torch


def add_json_argument(parser: argparse.ArgumentParser) -> None:
    """The ``--json PATH`` option every benchmark takes."""
    parser.add_argument("--json", type=Path, default=None, help="also write the results as JSON to PATH")


def time_ms(fn: Callable[[], object], repeats: int, warmup: int = 1) -> dict:
    """Run ``fn`` ``warmup`` times untimed (JIT compilation, caches), then ``repeats`` times.

    Returns ``{"median_ms", "min_ms", "cpu_median_ms", "runs"}``: wall-clock milliseconds and the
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
        info["numba_threads"] = numba.get_num_threads()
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
