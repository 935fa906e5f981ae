"""numba kernel of Algorithm 1 on quantised caches (``quantized.fuse_torch`` is the torch reference,
the same bits: the same float32 operations in the same order, sums left to right)."""

from __future__ import annotations

import functools

import numba
import numpy as np
import torch

from .quantized import CANDIDATES


_CANDIDATES = CANDIDATES.numpy().copy()  # [32] float32


BLOCK = 128
"""Rows that a block kernel rounds together (slot-major [S, BLOCK] work arrays, a few KB: L1)."""
SPECIALISED = 5
"""Rows of up to this many live slots (all rows of the default cache_length 6) are rounded by a kernel
compiled for their count (the slot loop unrolled, everything in registers); longer ones by the generic
kernel (its slot loops run from memory: slower per slot). Each kernel adds ~1 s to the first, uncached compilation."""


@functools.cache
def _block_kernel(slots: int):
    """The kernel that rounds a block of rows whose live slots are their first ``slots`` (0: any count,
    given at run time; slower), as quantized.quantize_weights does:

    ``kernel(s, n, cand, wt, tot, pt, top, ok, best_err, best_mult, qt)``: wt [>= s, BLOCK] float32 raw
    weights of ``n`` rows held slot-major (column i = row i; slots >= s of a row are dead: not > 0),
    tot [BLOCK] float32 each row's total over all of its slots (left to right) -> qt [>= s, BLOCK]
    float32 rounded weights (integers 0..255) of slots < s; pt, top, ok, best_err, best_mult: scratch.

    The rows run in the inner loop (vectorised, 8 per instruction), the candidates outside it: every
    float32 operation that reaches a decision is the reference's, in its order (sums left to right, a
    row keeps the first candidate with the smallest error: strict ``<``, candidates in order). A dead
    slot is left out: it has share 0, rounds to 0 at any finite multiplier and adds exactly 0 to a
    candidate's sum and to its (non-negative) error; where the multiplier is not finite (non-finite
    weights) every live slot's error is NaN already, and the row is 0 either way."""
    fixed = slots

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def kernel(s_run, n, cand, wt, tot, pt, top, ok, best_err, best_mult, qt):  # pragma: no cover - jitted
        s = fixed if fixed > 0 else s_run
        zero, half, one = np.float32(0.0), np.float32(0.5), np.float32(1.0)
        for i in range(n):
            t = tot[i]
            good = t > 0
            d = t if good else one
            x = wt[0, i]
            m = x / d if x > 0 else zero                                # exact shares p_j
            pt[0, i] = m
            for j in range(1, s):
                x = wt[j, i]
                v = x / d if x > 0 else zero
                pt[j, i] = v
                m = v if v > m else m                                   # the largest share
            top[i] = m if good else one
            ok[i] = one if good else zero
            best_err[i] = np.float32(np.inf)
            best_mult[i] = zero
        for k in range(cand.shape[0]):
            c = cand[k]
            for i in range(n):
                mult = c / top[i]
                qs = np.floor(pt[0, i] * mult + half)
                for j in range(1, s):
                    qs += np.floor(pt[j, i] * mult + half)              # sum q, left to right
                qd = qs if qs > 0 else one
                e = abs(np.floor(pt[0, i] * mult + half) / qd - pt[0, i])
                for j in range(1, s):
                    e += abs(np.floor(pt[j, i] * mult + half) / qd - pt[j, i])   # L1 share error
                be = best_err[i]
                bm = best_mult[i]
                better = e < be
                # "+ zero" (exact: be >= +0, bm > 0 or +0) keeps the stores unconditional; a masked
                # store (vmaskmovps, what "x[i] = e if better else x[i]" compiles to) costs 2x here
                best_err[i] = e if better else be + zero
                best_mult[i] = mult if better else bm + zero
        for j in range(s):
            for i in range(n):
                keep = (ok[i] > 0) & (best_err[i] < np.inf) & (wt[j, i] > 0)   # never better: 0 (torch's zeros)
                qt[j, i] = np.floor(pt[j, i] * best_mult[i] + half) if keep else zero

    return kernel


_K = tuple(_block_kernel(n) for n in range(SPECIALISED + 1))   # _K[0]: the generic kernel
_K0, _K1, _K2, _K3, _K4, _K5 = _K


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _round_block(s, n, cand, wt, tot, pt, top, ok, best_err, best_mult, qt):  # pragma: no cover - jitted
    """Rounds ``n`` queued rows of ``s`` live slots (:func:`_block_kernel`, the one compiled for ``s``)."""
    a = (n, cand, wt, tot, pt, top, ok, best_err, best_mult, qt)
    if s == 1:
        _K1(s, *a)
    elif s == 2:
        _K2(s, *a)
    elif s == 3:
        _K3(s, *a)
    elif s == 4:
        _K4(s, *a)
    elif s == 5:
        _K5(s, *a)
    else:
        _K0(s, *a)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _queues(S):  # pragma: no cover - jitted
    """Work arrays of the rounding queues of rows of S slots: one queue per live count n = 1..S (wq [S+1, S,
    BLOCK] weights slot-major, tq [S+1, BLOCK] totals, rq [S+1, BLOCK] the caller's row ids, cnt [S+1]) and
    the block kernels' scratch (pt, qt [S, BLOCK]; top, ok, best_err, best_mult [BLOCK])."""
    f = np.float32
    return (np.zeros((S + 1, S, BLOCK), f), np.zeros((S + 1, BLOCK), f), np.zeros((S + 1, BLOCK), np.int64),
            np.zeros(S + 1, np.int64), np.empty((S, BLOCK), f), np.empty((S, BLOCK), f), np.empty(BLOCK, f),
            np.empty(BLOCK, f), np.empty(BLOCK, f), np.empty(BLOCK, f))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _live_count(w):  # pragma: no cover - jitted
    """1 + the last slot of w [S] that is live (> 0); 0 for a row without one."""
    n = 0
    for j in range(w.shape[0]):
        if w[j] > 0:
            n = j + 1
    return n


@numba.njit(cache=True, nogil=True, error_model="numpy")  # serial, like the float kernel in _fields_numba
def _update_quantized(gi, entry, wl, wg, u, g_sidx, g_q, cand):  # pragma: no cover - jitted
    """Algorithm 1 on quantised rows ``gi`` [P] (quantized.fuse_torch), in place. Each row's raw weights
    after the insertion wait in the queue of its live count; a full queue is rounded at once
    (:func:`_round_block`) and its rows written (each map row is in ``gi`` once, so the order of the
    writes does not matter)."""
    S = g_sidx.shape[1]
    wq, tq, rq, cnt, pt, qt, top, ok, best_err, best_mult = _queues(S)
    iq = np.empty((S + 1, BLOCK, S), np.int64)   # the queued rows' ids after the insertion
    ids = np.empty(S, np.int64)
    w = np.empty(S, np.float32)
    P = gi.shape[0]
    for p in range(P + 1):
        if p < P:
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
            n = _live_count(w)
            c = cnt[n]
            for j in range(n):
                wq[n, j, c] = w[j]
            for j in range(S):
                iq[n, c, j] = ids[j]
            tq[n, c] = total
            rq[n, c] = g
            cnt[n] = c + 1
        for n in range(S + 1):
            c = cnt[n]
            if c == 0 or (c < BLOCK and p < P):
                continue
            if n > 0:
                _round_block(n, c, cand, wq[n], tq[n], pt, top, ok, best_err, best_mult, qt)
            for i in range(c):
                g = rq[n, i]
                for j in range(S):
                    q = np.uint8(qt[j, i]) if j < n else np.uint8(0)
                    g_q[g, j] = q
                    g_sidx[g, j] = iq[n, i, j] if q > 0 else 0  # rounded to 0: dead, id 0
            cnt[n] = 0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _quantize_rows(w, q, cand):  # pragma: no cover - jitted
    """quantized.quantize_weights of w [P, S] float32 -> q [P, S] uint8 (the rows queued by live count)."""
    P, S = w.shape
    wq, tq, rq, cnt, pt, qt, top, ok, best_err, best_mult = _queues(S)
    for p in range(P + 1):
        if p < P:
            total = w[p, 0]
            for j in range(1, S):
                total += w[p, j]
            n = _live_count(w[p])
            c = cnt[n]
            for j in range(n):
                wq[n, j, c] = w[p, j]
            tq[n, c] = total
            rq[n, c] = p
            cnt[n] = c + 1
        for n in range(S + 1):
            c = cnt[n]
            if c == 0 or (c < BLOCK and p < P):
                continue
            if n > 0:
                _round_block(n, c, cand, wq[n], tq[n], pt, top, ok, best_err, best_mult, qt)
            for i in range(c):
                r = rq[n, i]
                for j in range(S):
                    q[r, j] = np.uint8(qt[j, i]) if j < n else np.uint8(0)
            cnt[n] = 0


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
