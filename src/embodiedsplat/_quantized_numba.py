"""numba kernel of Algorithm 1 on quantised caches (``quantized.fuse_torch`` is the torch reference,
the same bits: the same float32 operations in the same order, sums left to right)."""

from __future__ import annotations

import numba
import numpy as np
import torch

from .quantized import CANDIDATES


_CANDIDATES = CANDIDATES.numpy().copy()  # [32] float32


@numba.njit(cache=True, nogil=True)
def _quantize_row(w, q_out, cand):  # pragma: no cover - jitted
    """w [S] float32 raw weights (sorted descending, 0 = dead) -> q_out [S] uint8 (quantized.quantize_weights)."""
    s = w.shape[0]
    total = w[0]
    for j in range(1, s):
        total += w[j]
    if not total > 0:
        for j in range(s):
            q_out[j] = 0
        return
    p = np.empty(s, np.float32)
    q = np.empty(s, np.float32)
    top = np.float32(0.0)
    for j in range(s):
        p[j] = w[j] / total if w[j] > 0 else np.float32(0.0)
        top = max(top, p[j])
    best_err = np.float32(np.inf)
    for k in range(cand.shape[0]):
        mult = cand[k] / top
        qs = np.float32(0.0)
        for j in range(s):
            q[j] = np.floor(p[j] * mult + np.float32(0.5)) if w[j] > 0 else np.float32(0.0)
            qs += q[j]
        err = np.float32(0.0)
        for j in range(s):
            err += abs(q[j] / qs - p[j])
        if err < best_err:
            best_err = err
            for j in range(s):
                q_out[j] = np.uint8(q[j])


@numba.njit(cache=True, nogil=True)  # serial, like the float kernel in _fields_numba
def _update_quantized(gi, entry, wl, wg, u, g_sidx, g_q, cand):  # pragma: no cover - jitted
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
        qs = np.float32(g_q[g, 0])
        for j in range(1, S):
            qs += np.float32(g_q[g, j])
        step = (u[p] / gc) / qs if qs > 0 else np.float32(0.0)  # raw weight j = q_j / sum q * U / omega_g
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
        _quantize_row(w, qrow, cand)
        for j in range(S):
            g_q[g, j] = qrow[j]
            g_sidx[g, j] = ids[j] if qrow[j] > 0 else 0  # rounded to 0: dead, id 0


@numba.njit(cache=True, nogil=True)
def _quantize_rows(w, q, cand):  # pragma: no cover - jitted
    for i in range(w.shape[0]):
        _quantize_row(w[i], q[i], cand)


def quantize_weights_numba(w: torch.Tensor) -> torch.Tensor:
    """quantized.quantize_weights on CPU: [P, S] float32 -> [P, S] uint8, the same bits."""
    src = np.ascontiguousarray(w.float().numpy())
    q = np.empty(src.shape, np.uint8)
    _quantize_rows(src, q, _CANDIDATES)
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
    _update_quantized(gi.numpy(), entry.numpy(), wl.numpy(), wg.numpy(), u, sem_idx.numpy(), sem_w.numpy(), _CANDIDATES)
    sem_scale[gi] = torch.from_numpy(u).to(sem_scale.dtype)
