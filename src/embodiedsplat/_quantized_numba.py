"""numba kernel of Algorithm 1 on quantised caches (``quantized.fuse_torch`` is the torch reference,
the same bits: the same float32 operations in the same order, sums left to right)."""

from __future__ import annotations

import numba
import numpy as np
import torch

from .quantized import CANDIDATES


_CANDIDATES = CANDIDATES.numpy().copy()  # [32] float32


BLOCK = 128
"""Rows that :func:`_quantize_block` rounds together (slot-major [S, BLOCK] work arrays, a few KB: L1)."""


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _scratch(s):  # pragma: no cover - jitted
    """The work arrays of :func:`_quantize_block` for rows of ``s`` slots: wt, pt, qt [S, BLOCK] and
    ok, top, qd, err, best_err, best [BLOCK] (all float32)."""
    return (np.zeros((s, BLOCK), np.float32), np.empty((s, BLOCK), np.float32), np.empty((s, BLOCK), np.float32),
            np.empty(BLOCK, np.float32), np.empty(BLOCK, np.float32), np.empty(BLOCK, np.float32),
            np.empty(BLOCK, np.float32), np.empty(BLOCK, np.float32), np.empty(BLOCK, np.float32))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _quantize_block(n, cand, wt, pt, qt, ok, top, qd, err, best_err, best):  # pragma: no cover - jitted
    """quantized.quantize_weights of ``n`` rows held slot-major: wt [S, BLOCK] float32 raw weights (column
    i = row i, sorted descending, 0 = dead) -> qt [S, BLOCK] float32 rounded weights (integers 0..255).

    The rows run in the inner loops (vectorised, 8 per instruction), the candidates in the outer one:
    every float32 operation is the reference's, in its order (``torch.where`` as selects, sums left to
    right), so the bits are the same; a row keeps the first candidate with the smallest error (strict
    ``<``, candidates in order), whose rounding is recomputed at the end."""
    s = wt.shape[0]
    for i in range(n):
        qd[i] = wt[0, i]
    for j in range(1, s):
        for i in range(n):
            qd[i] += wt[j, i]                                      # the row total, left to right
    for i in range(n):
        ok[i] = np.float32(1.0) if qd[i] > 0 else np.float32(0.0)
        qd[i] = qd[i] if qd[i] > 0 else np.float32(1.0)
    for j in range(s):
        for i in range(n):
            x = wt[j, i]
            pt[j, i] = x / qd[i] if x > 0 else np.float32(0.0)     # exact shares p_j
    for i in range(n):
        top[i] = pt[0, i]
    for j in range(1, s):
        for i in range(n):
            top[i] = pt[j, i] if pt[j, i] > top[i] else top[i]     # the largest share (amax)
    for i in range(n):
        top[i] = top[i] if ok[i] > 0 else np.float32(1.0)
        best_err[i] = np.float32(np.inf)
        best[i] = np.float32(-1.0)
    for k in range(cand.shape[0]):
        c = cand[k]
        for i in range(n):
            top_i = c / top[i]                                      # the candidate's multiplier
            err[i] = top_i                                          # (kept in err until the sum needs it)
        for i in range(n):
            v = np.floor(pt[0, i] * err[i] + np.float32(0.5)) if wt[0, i] > 0 else np.float32(0.0)
            qt[0, i] = v
            qd[i] = v
        for j in range(1, s):
            for i in range(n):
                v = np.floor(pt[j, i] * err[i] + np.float32(0.5)) if wt[j, i] > 0 else np.float32(0.0)
                qt[j, i] = v
                qd[i] += v                                          # sum q, left to right
        for i in range(n):
            qd[i] = qd[i] if qd[i] > 0 else np.float32(1.0)
            err[i] = abs(qt[0, i] / qd[i] - pt[0, i])
        for j in range(1, s):
            for i in range(n):
                err[i] += abs(qt[j, i] / qd[i] - pt[j, i])         # L1 share error, left to right
        kf = np.float32(k)
        for i in range(n):
            better = err[i] < best_err[i]
            best_err[i] = err[i] if better else best_err[i]
            best[i] = kf if better else best[i]
    for i in range(n):
        k = int(best[i])
        if ok[i] > 0 and k >= 0:
            mult = cand[k] / top[i]
            for j in range(s):
                qt[j, i] = np.floor(pt[j, i] * mult + np.float32(0.5)) if wt[j, i] > 0 else np.float32(0.0)
        else:
            for j in range(s):
                qt[j, i] = np.float32(0.0)


@numba.njit(cache=True, nogil=True, error_model="numpy")  # serial, like the float kernel in _fields_numba
def _update_quantized(gi, entry, wl, wg, u, g_sidx, g_q, cand):  # pragma: no cover - jitted
    """Algorithm 1 on quantised rows ``gi`` [P] (quantized.fuse_torch), in place. Each row's raw weights
    (after the insertion) wait in a block; a full block is rounded at once (:func:`_quantize_block`)."""
    S = g_sidx.shape[1]
    ids = np.empty((BLOCK, S), np.int64)
    rows = np.empty(BLOCK, np.int64)
    wt, pt, qt, ok, top, qd, err, best_err, best = _scratch(S)
    w = np.empty(S, np.float32)
    n = 0
    P = gi.shape[0]
    for p in range(P):
        g = gi[p]
        lc = wl[p]
        gc = wg[p]
        den = lc + gc
        if entry[p] < 0:  # no instance: the raw weights stay, omega_g grows (eq. 2b)
            u[p] = u[p] * (den / gc)
        else:
            qs = np.float32(g_q[g, 0])
            for j in range(1, S):
                qs += np.float32(g_q[g, j])
            step = (u[p] / gc) / qs if qs > 0 else np.float32(0.0)  # raw weight j = q_j / sum q * U / omega_g
            keep = gc / den  # line 3
            new_w = (lc / den) * lc  # line 4
            pos = 0
            for j in range(S):
                w[j] = (np.float32(g_q[g, j]) * step) * keep
                ids[n, j] = g_sidx[g, j]
                if w[j] >= new_w:
                    pos += 1
            if pos < S:  # lines 5-6: insert after every weight >= new_w, drop the tail
                for j in range(S - 1, pos, -1):
                    w[j] = w[j - 1]
                    ids[n, j] = ids[n, j - 1]
                w[pos] = new_w
                ids[n, pos] = entry[p]
            total = w[0]
            for j in range(1, S):
                total += w[j]
            u[p] = total * den
            for j in range(S):
                wt[j, n] = w[j]
            rows[n] = g
            n += 1
        if n == BLOCK or (p == P - 1 and n > 0):
            _quantize_block(n, cand, wt, pt, qt, ok, top, qd, err, best_err, best)
            for i in range(n):
                r = rows[i]
                for j in range(S):
                    q = np.uint8(qt[j, i])
                    g_q[r, j] = q
                    g_sidx[r, j] = ids[i, j] if q > 0 else 0  # rounded to 0: dead, id 0
            n = 0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _quantize_rows(w, q, cand):  # pragma: no cover - jitted
    S = w.shape[1]
    wt, pt, qt, ok, top, qd, err, best_err, best = _scratch(S)
    for r0 in range(0, w.shape[0], BLOCK):
        n = min(BLOCK, w.shape[0] - r0)
        for i in range(n):
            for j in range(S):
                wt[j, i] = w[r0 + i, j]
        _quantize_block(n, cand, wt, pt, qt, ok, top, qd, err, best_err, best)
        for i in range(n):
            for j in range(S):
                q[r0 + i, j] = np.uint8(qt[j, i])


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
