"""numba kernel of ``fields.SparseField.fuse_pairs`` (Algorithm 1; the torch reference is
``semantics.update_sparse_caches``, which is also the CUDA path)."""

from __future__ import annotations

import numba
import torch


@numba.njit(cache=True, nogil=True, error_model="numpy")  # numpy: no zero check per division; serial, like the geometry fusion it runs beside (~0.5 ms for 60K pairs)
def _update_caches(gi, entry, wl, wg, g_sidx, g_sw):  # pragma: no cover - jitted
    S = g_sidx.shape[1]
    for p in range(gi.shape[0]):
        if entry[p] < 0:  # no new evidence: the cache stays as it is
            continue
        g = gi[p]
        den = wl[p] + wg[p]
        keep = wg[p] / den  # line 3: scale the carried-over weights
        new_w = (wl[p] / den) * wl[p]  # line 4: Omega_l(i, 0) = omega_l(i)
        # lines 5-6 on a cache sorted by weight (descending): insert after every weight >= new_w
        # (a stable sort), drop the tail slot
        pos = 0
        for j in range(S):
            g_sw[g, j] = g_sw[g, j] * keep
            if g_sw[g, j] >= new_w:
                pos += 1
        if pos < S:
            for j in range(S - 1, pos, -1):
                g_sw[g, j] = g_sw[g, j - 1]
                g_sidx[g, j] = g_sidx[g, j - 1]
            g_sw[g, pos] = new_w
            g_sidx[g, pos] = entry[p]


def update_caches_numba(
    sem_idx: torch.Tensor,  # [M, S] int32, contiguous CPU (written in place)
    sem_w: torch.Tensor,  # [M, S] float32, contiguous CPU (written in place)
    gi: torch.Tensor,  # [P] int64 global ids, each at most once
    entry: torch.Tensor,  # [P] int64 codebook id of the local Gaussian, -1 = none
    wl: torch.Tensor,  # [P] float32 local confidences
    wg: torch.Tensor,  # [P] float32 global confidences before this frame's fusion
) -> None:
    _update_caches(gi.numpy(), entry.numpy(), wl.numpy(), wg.numpy(), sem_idx.numpy(), sem_w.numpy())
