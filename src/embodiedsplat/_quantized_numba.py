"""numba kernel of Algorithm 1 on quantised caches (``quantized.fuse_torch`` is the torch reference,
the same bits: the same float32 operations in the same order, sums left to right)."""

from __future__ import annotations

import numba
import numpy as np
import torch

from .quantized import QUANT


@numba.njit(cache=True, nogil=True)
def _quantize_row(w, q_out):  # pragma: no cover - jitted
    """w [S] float32 raw weights (sorted descending, 0 = dead) -> q_out [S] uint8 (quantized.quantize_weights)."""
    s = w.shape[0]
    total = w[0]
    for j in range(1, s):
        total += w[j]
    if not total > 0:
        for j in range(s):
            q_out[j] = 0
        return
    frac = np.empty(s, np.float32)
    low = np.empty(s, np.int64)
    lowsum = np.float32(0.0)
    for j in range(s):
        if w[j] > 0:
            share = (w[j] * np.float32(QUANT)) / total
            f = np.floor(share)
            low[j] = np.int64(f)
            frac[j] = share - f
        else:
            low[j] = 0
            frac[j] = -1.0
        lowsum += np.float32(low[j])
    rem = np.int64(np.float32(QUANT) - lowsum)
    for j in range(s):
        rank = 0
        for k in range(s):  # stable descending rank: larger fractions first, ties by slot
            if frac[k] > frac[j] or (frac[k] == frac[j] and k < j):
                rank += 1
        q_out[j] = low[j] + (1 if (w[j] > 0 and rank < rem) else 0)


@numba.njit(cache=True, nogil=True)  # serial, like the float kernel in _fields_numba
def _update_quantized(gi, entry, wl, wg, u, g_sidx, g_q):  # pragma: no cover - jitted
    S = g_sidx.shape[1]
    w = np.empty(S, np.float32)
    ids = np.empty(S, np.int64)
    qrow = np.empty(S, np.uint8)
    for p in range(gi.shape[0]):
        g = gi[p]
        lc = wl[p]
        gc = wg[p]
        den = lc + gc
        if entry[p] < 0:  # no instance: the raw weights stay, omega_g grows (eq. 2b)
            u[p] = u[p] * (den / gc)
            continue
        step = (u[p] / gc) / np.float32(QUANT)
        keep = gc / den  # line 3
        new_w = (lc / den) * lc  # line 4
        pos = 0
        for j in range(S):
            w[j] = (np.float32(g_q[g, j]) * step) * keep
            ids[j] = g_sidx[g, j]
            if w[j] >= new_w:
                pos += 1
        if pos < S:  # lines 5-6: insert after every weight >= new_w, drop the tail
            for j in range(S - 1, pos, -1):
                w[j] = w[j - 1]
                ids[j] = ids[j - 1]
            w[pos] = new_w
            ids[pos] = entry[p]
        total = w[0]
        for j in range(1, S):
            total += w[j]
        u[p] = total * den
        _quantize_row(w, qrow)
        for j in range(S):
            g_q[g, j] = qrow[j]
            g_sidx[g, j] = ids[j] if qrow[j] > 0 else 0  # rounded to 0: dead, id 0


@numba.njit(cache=True, nogil=True)
def _quantize_rows(w, q):  # pragma: no cover - jitted
    for i in range(w.shape[0]):
        _quantize_row(w[i], q[i])


def quantize_weights_numba(w: torch.Tensor) -> torch.Tensor:
    """quantized.quantize_weights on CPU: [P, S] float32 -> [P, S] uint8, the same bits."""
    src = np.ascontiguousarray(w.float().numpy())
    q = np.empty(src.shape, np.uint8)
    _quantize_rows(src, q)
    return torch.from_numpy(q)


def update_quantized_numba(
    sem_idx: torch.Tensor,  # [M, S] int16 / int32, contiguous CPU (written in place)
    sem_w: torch.Tensor,  # [M, S] uint8, contiguous CPU (written in place)
    sem_scale: torch.Tensor,  # [M] float16 U (written)
    gi: torch.Tensor,  # [P] int64 global ids, each at most once
    entry: torch.Tensor,  # [P] int64 codebook id of the local Gaussian, -1 = none
    wl: torch.Tensor,  # [P] float32 local confidences
    wg: torch.Tensor,  # [P] float32 global confidences before this frame's fusion
) -> None:
    u = sem_scale.index_select(0, gi).float().numpy().copy()  # [P] float32, updated by the kernel
    _update_quantized(gi.numpy(), entry.numpy(), wl.numpy(), wg.numpy(), u, sem_idx.numpy(), sem_w.numpy())
    sem_scale[gi] = torch.from_numpy(u).to(sem_scale.dtype)
