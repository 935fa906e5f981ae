"""uint8-weight fusion (``_quantized_numba.update_quantized_numba``) old vs new, interleaved in one process.

Streams the 7-Scenes frames of ``bench/fusion.py`` (synthetic 80x80 px instance ids, random features)
through ``OnlineMapper(MapConfig(codebook_dtype="int11", semantic_weight_dtype="uint8"), threads=1)`` and
records every call of the quantised fusion kernel: the fused rows' ids, weights and scales before the
call, the codebook entries and both confidences. Then it replays the recorded calls (rows renumbered
0..P-1, the kernel's own work, gathers and scatters included) with the kernel module of ``--old-rev``
(git) and the working tree's, alternating old and new on every repeat so that the load of a shared
machine falls on both alike, and reports the CPU time of the calling thread per keyframe.

Checks, on every recorded call: old == new == ``quantized.fuse_torch`` (the torch reference) bit for
bit, ids, weights and scales. Prints a table; ``--json`` writes it.
Usage: ``python bench/quant_fusion_ab.py [--old-rev main] [--frames 400] [--repeats 5] [--json PATH]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_json_argument, load_old, machine_info, write_json  # noqa: E402

from embodiedsplat import MapConfig, OnlineMapper, _quantized_numba, quantized, semantics  # noqa: E402
from embodiedsplat.datasets import SevenScenesDataset, default_data_root  # noqa: E402


def record(data: Path, frames: int, dim: int, stride: int) -> tuple[list[tuple], int]:
    """The quantised fusion calls of a ``frames``-frame stream: [(idx, w, scale, entry, wl, wg)] (rows
    renumbered 0..P-1, the state before the call) and the number of keyframes."""
    calls: list[tuple] = []
    real = _quantized_numba.update_quantized_numba

    def spy(sem_idx, sem_w, sem_scale, gi, entry, wl, wg):
        calls.append((sem_idx[gi].clone(), sem_w[gi].clone(), sem_scale[gi].clone(), entry.clone(), wl.clone(),
                      wg.clone()))
        real(sem_idx, sem_w, sem_scale, gi, entry, wl, wg)

    ds = SevenScenesDataset(data)
    mapper = OnlineMapper(MapConfig(stride=stride, codebook_dtype="int11", semantic_weight_dtype="uint8"), threads=1)
    gen = torch.Generator().manual_seed(0)
    _quantized_numba.update_quantized_numba = spy
    try:
        for i in range(min(frames, len(ds))):
            frame = ds[i]
            ids = (torch.arange(frame.height)[:, None] // 80) * 8 + torch.arange(frame.width)[None, :] // 80
            frame = frame.with_perception(ids, torch.randn(int(ids.max()) + 1, dim, generator=gen), "synthetic")
            mapper.add_frame(frame)
    finally:
        _quantized_numba.update_quantized_numba = real
    return calls, int(mapper.stats()["keyframes"])


def replay(fn, calls: list[tuple]) -> tuple[float, float, list[tuple]]:
    """Runs ``fn`` (update_quantized_numba's signature) on copies of every call: (thread CPU s, wall s, outputs)."""
    inputs = [(c[0].clone(), c[1].clone(), c[2].clone(), torch.arange(c[0].shape[0]), *c[3:]) for c in calls]
    t, c = time.perf_counter(), time.thread_time()
    for a in inputs:
        fn(*a)
    cpu, wall = time.thread_time() - c, time.perf_counter() - t
    return cpu, wall, [a[:3] for a in inputs]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old-rev", default="main", help="git revision of the old kernel module")
    ap.add_argument("--data", type=Path, default=default_data_root() / "7scenes-redkitchen")
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    add_json_argument(ap)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    tmp = tempfile.TemporaryDirectory()
    old = load_old(args.old_rev, Path(tmp.name), "_quantized_numba")
    new = _quantized_numba
    load_start = os.getloadavg()
    calls, keyframes = record(args.data, args.frames, args.dim, args.stride)
    rows = sum(c[0].shape[0] for c in calls)
    with_entry = sum(int((c[3] >= 0).sum()) for c in calls)

    # bit for bit: old == new == torch reference, on every call
    _, _, out_old = replay(old.update_quantized_numba, calls)
    _, _, out_new = replay(new.update_quantized_numba, calls)

    def ref(idx, w, scale, gi, entry, wl, wg):
        quantized.fuse_torch(idx, w, scale, gi, entry, wl, wg, semantics.update_sparse_caches)

    _, _, out_ref = replay(ref, calls)
    same_old = all(torch.equal(x, y) for a, b in zip(out_old, out_new, strict=True) for x, y in zip(a, b, strict=True))
    same_ref = all(torch.equal(x, y) for a, b in zip(out_ref, out_new, strict=True) for x, y in zip(a, b, strict=True))
    live = torch.cat([(o[1] > 0).sum(1) for o in out_new])
    times = {"old": [], "new": []}
    walls = {"old": [], "new": []}
    for r in range(args.repeats):
        order = ("old", "new") if r % 2 == 0 else ("new", "old")
        for name in order:
            cpu, wall, _ = replay((old if name == "old" else new).update_quantized_numba, calls)
            times[name].append(cpu)
            walls[name].append(wall)
    ms = {k: 1e3 * statistics.median(v) / keyframes for k, v in times.items()}
    result = {
        "old_rev": args.old_rev,
        "frames": args.frames,
        "keyframes": keyframes,
        "calls": len(calls),
        "rows_per_keyframe": rows / keyframes,
        "rows_with_entry_fraction": with_entry / max(rows, 1),
        "live_slots_histogram": torch.bincount(live, minlength=6).tolist(),
        "bit_identical_old_new": same_old,
        "bit_identical_torch_new": same_ref,
        "old_cpu_ms_per_keyframe": ms["old"],
        "new_cpu_ms_per_keyframe": ms["new"],
        "old_wall_ms_per_keyframe": 1e3 * statistics.median(walls["old"]) / keyframes,
        "new_wall_ms_per_keyframe": 1e3 * statistics.median(walls["new"]) / keyframes,
        "cpu_ratio_old_over_new": ms["old"] / ms["new"],
        "old_cpu_ns_per_row": 1e9 * statistics.median(times["old"]) / max(rows, 1),
        "new_cpu_ns_per_row": 1e9 * statistics.median(times["new"]) / max(rows, 1),
        "repeats": args.repeats,
        "load_average_start": list(load_start),
        "load_average_end": list(os.getloadavg()),
        "machine": machine_info(),
    }
    print(f"{'metric':<34}{'value':>16}")
    for k, v in result.items():
        if k != "machine":
            print(f"{k:<34}{v:>16.3f}" if isinstance(v, float) else f"{k:<34}{str(v):>16}")
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
