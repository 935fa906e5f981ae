"""3D boxes of the best-matching regions of one query's per-Gaussian scores.

The best ``1 - BOX_QUANTILE`` of the positively scoring Gaussians (at least ``BOX_MIN_COUNT``, at
most ``BOX_MAX_POINTS``; :func:`candidate_count`) are voxelised at ``BOX_VOXEL`` metres; the
26-connected components of the occupied voxels (found on the occupied voxels only, no dense grid)
with at least ``BOX_MIN_COUNT`` Gaussians are the regions, ranked by summed score. The candidates
are the first rows of the ranked selection (:mod:`.select`), so boxes need no more than the best
``BOX_MAX_POINTS`` rows of a column and its positive count.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit

from ..errors import SearchError
from .select import select_top

BOX_QUANTILE = 0.98
BOX_MAX_POINTS = 5_000
BOX_MIN_COUNT = 10
BOX_VOXEL = 0.05

# 13 of the 26 neighbour offsets; the other 13 are their opposites (the voxel graph is undirected)
_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) > (0, 0, 0)], dtype=np.int64)


def candidate_count(n_pos: int, quantile: float = BOX_QUANTILE, min_count: int = BOX_MIN_COUNT,
                    max_points: int = BOX_MAX_POINTS) -> int:
    """How many of the best-scoring Gaussians are box candidates, given ``n_pos`` positive scores (0 = none)."""
    if n_pos < min_count:
        return 0
    return min(max(min_count, int(np.ceil((1.0 - quantile) * n_pos))), max_points, n_pos)


@njit(cache=True, nogil=True)
def _components(ukey, offsets):  # pragma: no cover - compiled
    """Connected components of the occupied voxels ``ukey`` [V] (sorted linear keys) under the key
    ``offsets`` [13] of half the 26 neighbours (union-find) -> (count, label [V] in 0..count-1)."""
    v = len(ukey)
    parent = np.arange(v)
    for d in offsets:                      # d > 0: the neighbour of voxel i is at key ukey[i] + d, if occupied
        i = j = 0
        while i < v and j < v:             # a merge of ukey + d with ukey (both ascend); the steps are
            target = ukey[i] + d           # arithmetic, not branches (whether j moves on is data-dependent)
            u = ukey[j]
            on = u < target
            j += on                        # the first j with ukey[j] >= target, as i ascends
            if u == target:
                a, b = i, j
                while parent[a] != a:      # find with path halving
                    parent[a] = parent[parent[a]]
                    a = parent[a]
                while parent[b] != b:
                    parent[b] = parent[parent[b]]
                    b = parent[b]
                if a != b:
                    parent[max(a, b)] = min(a, b)
            i += 1 - on
    label = np.empty(v, np.int64)
    n = 0
    for i in range(v):                     # roots first appear at their smallest member
        r = i
        while parent[r] != r:
            r = parent[r]
        if r == i:
            label[i] = n
            n += 1
        else:
            label[i] = label[r]
    return n, label


def region_boxes(means: torch.Tensor, scores: torch.Tensor, n_boxes: int = 3) -> list[dict]:
    """Boxes of the best-matching regions of one query: ``means`` [M, 3] float32 centres, ``scores``
    [M] float (see the module doc); as :func:`boxes_of_points` returns them."""
    if not isinstance(means, torch.Tensor) or means.ndim != 2 or means.shape[1] != 3:
        raise SearchError("means", f"got {_shape(means)}, expected a [M, 3] torch.Tensor")
    if not isinstance(scores, torch.Tensor) or scores.reshape(-1).shape[0] != means.shape[0]:
        raise SearchError("scores", f"got {_shape(scores)}, expected [M] = [{means.shape[0]}] scores")
    n_boxes = _check_count(n_boxes, "n_boxes")
    if n_boxes == 0 or scores.numel() == 0:
        return []
    rows, vals, n_pos = select_top(scores.reshape(-1, 1), BOX_MAX_POINTS)
    k = candidate_count(int(n_pos[0]))
    idx = rows[0, :k].to(means.device)
    return boxes_of_points(means[idx].cpu().numpy(), vals[0, :k].cpu().numpy(), n_boxes)


def _shape(x) -> object:
    return tuple(x.shape) if hasattr(x, "shape") else type(x).__name__


def _check_count(n, field: str) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 0:
        raise SearchError(field, f"got {n!r}, expected an integer >= 0")
    return int(n)


def boxes_of_points(pts: np.ndarray, val: np.ndarray, n_boxes: int = 3, voxel: float = BOX_VOXEL,
                    min_count: int = BOX_MIN_COUNT) -> list[dict]:
    """Boxes of the 26-connected regions of candidate points ``pts`` [P, 3] with scores ``val`` [P].

    Returns up to ``n_boxes`` dicts (min, max, center, score = mean, count), best summed score first.
    The work is two compiled calls and numpy's sort of the voxel keys, all releasing the GIL
    (:func:`_voxel_keys`, :func:`_boxes`), so the answers of one batch are built on all cores at once.
    """
    pts = np.ascontiguousarray(pts, np.float64)
    val = np.ascontiguousarray(val, np.float64).reshape(-1)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(val) != len(pts):
        raise SearchError("pts", f"got points {pts.shape} and scores {val.shape}, expected [P, 3] and [P]")
    if not (np.isfinite(pts).all() and np.isfinite(val).all()):
        raise SearchError("pts", "points and scores must be finite")
    if not (np.isfinite(voxel) and voxel > 0):
        raise SearchError("voxel", f"got {voxel!r}, expected a finite size > 0 (metres)")
    n_boxes, min_count = _check_count(n_boxes, "n_boxes"), max(1, _check_count(min_count, "min_count"))
    if n_boxes == 0 or len(pts) < min_count:
        return []
    key, d1, d2 = _voxel_keys(pts, float(voxel))
    order = np.argsort(key)   # numpy's sort (SIMD): ~8x numba's argsort of 5,000 keys; equal keys in any order
    bmin, bmax, score, count = _boxes(pts, val, key, order, d1, d2, int(n_boxes), int(min_count), _OFFSETS)
    center = (bmin + bmax) / 2
    return [{"min": lo, "max": hi, "center": c, "score": s, "count": n}
            for lo, hi, c, s, n in zip(bmin.round(4).tolist(), bmax.round(4).tolist(), center.round(4).tolist(),
                                       score.tolist(), count.tolist(), strict=True)]


@njit(cache=True, nogil=True)
def _voxel_keys(pts, voxel):  # pragma: no cover - compiled
    """Linear voxel keys [P] int64 of ``pts`` [P, 3] float64 (P >= 1) at ``voxel`` metres (doubled until the
    keys fit int64), and the strides (d1, d2) of the key's last two axes."""
    p = pts.shape[0]
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a] = pts[:, a].min()
        hi[a] = pts[:, a].max()
    span = np.floor((hi - lo) / voxel) + 3
    while span[0] * span[1] * span[2] > 2.0**62:                   # linear voxel keys must fit int64
        voxel *= 2
        span = np.floor((hi - lo) / voxel) + 3
    cell = np.empty((p, 3), np.int64)
    for i in range(p):
        for a in range(3):
            cell[i, a] = np.int64(np.floor((pts[i, a] - lo[a]) / voxel)) + 1  # >= 1: neighbours stay >= 0
    d1 = cell[:, 1].max() + 2
    d2 = cell[:, 2].max() + 2
    return (cell[:, 0] * d1 + cell[:, 1]) * d2 + cell[:, 2], d1, d2


@njit(cache=True, nogil=True)
def _boxes(pts, val, key, order, d1, d2, n_boxes, min_count, offsets):  # pragma: no cover - compiled
    """:func:`boxes_of_points` on ``pts`` [P, 3] float64, ``val`` [P] float64 (P >= 1), their voxel keys
    ``key`` [P] (:func:`_voxel_keys`) and an ``order`` [P] that sorts them -> the best ``n_boxes`` regions'
    (min [B, 3], max [B, 3], mean score [B], count [B])."""
    p = pts.shape[0]
    vox = np.empty(p, np.int64)                                      # [P] occupied voxel of each point
    ukey = np.empty(p, np.int64)                                     # [V] occupied voxels, ascending
    v = 0
    for t in range(p):
        i = order[t]
        if v == 0 or key[i] != ukey[v - 1]:
            ukey[v] = key[i]
            v += 1
        vox[i] = v - 1
    n, vlabel = _components(ukey[:v], (offsets[:, 0] * d1 + offsets[:, 1]) * d2 + offsets[:, 2])
    count = np.zeros(n, np.int64)
    total = np.zeros(n)
    cmin = np.full((n, 3), np.inf)
    cmax = np.full((n, 3), -np.inf)
    for i in range(p):                                               # in point order, as np.bincount sums
        c = vlabel[vox[i]]
        count[c] += 1
        total[c] += val[i]
        for a in range(3):
            cmin[c, a] = min(cmin[c, a], pts[i, a])
            cmax[c, a] = max(cmax[c, a], pts[i, a])
    rank = np.argsort(-total, kind="mergesort")                      # stable: ties by component order
    keep = np.empty(min(n_boxes, n), np.int64)
    b = 0
    for c in rank:
        if b == len(keep):
            break
        if count[c] >= min_count:
            keep[b] = c
            b += 1
    keep = keep[:b]
    return cmin[keep], cmax[keep], total[keep] / count[keep], count[keep]


