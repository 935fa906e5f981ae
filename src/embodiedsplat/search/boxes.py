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

_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)   # Fibonacci hashing of the voxel keys (the table's top bits)


def candidate_count(n_pos: int, quantile: float = BOX_QUANTILE, min_count: int = BOX_MIN_COUNT,
                    max_points: int = BOX_MAX_POINTS) -> int:
    """How many of the best-scoring Gaussians are box candidates, given ``n_pos`` positive scores (0 = none)."""
    if n_pos < min_count:
        return 0
    return min(max(min_count, int(np.ceil((1.0 - quantile) * n_pos))), max_points, n_pos)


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

    Returns up to ``n_boxes`` dicts (min, max, center, score = mean, count), best summed score first
    (ties: the region holding the smallest voxel key first). Coordinates and sums are float64 whatever
    the input's float dtype (float32 points are read as they are, not copied). The work is one compiled
    call that releases the GIL (:func:`_boxes`), so the answers of one batch are built on all cores at once.
    """
    pts = _as_float(pts)
    val = _as_float(val).reshape(-1)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(val) != len(pts):
        raise SearchError("pts", f"got points {pts.shape} and scores {val.shape}, expected [P, 3] and [P]")
    if not _all_finite(pts, val):
        raise SearchError("pts", "points and scores must be finite")
    if not (np.isfinite(voxel) and voxel > 0):
        raise SearchError("voxel", f"got {voxel!r}, expected a finite size > 0 (metres)")
    n_boxes, min_count = _check_count(n_boxes, "n_boxes"), max(1, _check_count(min_count, "min_count"))
    if n_boxes == 0 or len(pts) < min_count:
        return []
    bmin, bmax, score, count = _boxes(pts, val, float(voxel), int(n_boxes), int(min_count))
    center = (bmin + bmax) / 2
    return [{"min": lo, "max": hi, "center": c, "score": s, "count": n}
            for lo, hi, c, s, n in zip(bmin.round(4).tolist(), bmax.round(4).tolist(), center.round(4).tolist(),
                                       score.tolist(), count.tolist(), strict=True)]


def _as_float(x) -> np.ndarray:
    """float32 / float64 C-contiguous as given (no copy), anything else as float64."""
    x = np.asarray(x)
    return np.ascontiguousarray(x if x.dtype in (np.float32, np.float64) else x.astype(np.float64))


@njit(cache=True, nogil=True)
def _all_finite(pts, val):  # pragma: no cover - compiled
    """Whether ``pts`` [P, 3] and ``val`` [P] are all finite (one pass, no temporaries)."""
    for i in range(pts.shape[0]):
        if not (np.isfinite(pts[i, 0]) and np.isfinite(pts[i, 1]) and np.isfinite(pts[i, 2]) and np.isfinite(val[i])):
            return False
    return True


@njit(inline="always")
def _slot(slot_key, key, shift, mask):  # pragma: no cover - compiled
    """The open-addressing slot of ``key`` in ``slot_key`` (-1 = empty): where it is, or the empty one it would take."""
    h = np.int64((np.uint64(key) * _HASH_MUL) >> shift)
    while slot_key[h] != key and slot_key[h] != -1:
        h = (h + 1) & mask
    return h


@njit(inline="always")
def _root(parent, a):  # pragma: no cover - compiled
    """The root of ``a`` in the union-find forest ``parent``, halving the path on the way."""
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@njit(cache=True, nogil=True)
def _boxes(pts, val, voxel, n_boxes, min_count):  # pragma: no cover - compiled
    """:func:`boxes_of_points` on finite ``pts`` [P, 3] and ``val`` [P] (float32 or float64, P >= 1), in float64
    -> the best ``n_boxes`` regions' (min [B, 3], max [B, 3], mean score [B], count [B]).

    Voxel cells (offset by 1, so every neighbour cell is >= 0) as linear keys (c0 d1 + c1) d2 + c2, the voxel
    doubled until they fit int64; occupied voxels by an open-addressing hash of the keys (ids in order of first
    appearance, no sort); components by union-find over the 13 forward neighbours of each voxel, looked up in
    the hash; sums and bounds in point order."""
    p = pts.shape[0]
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a] = hi[a] = np.float64(pts[0, a])
    for i in range(1, p):
        for a in range(3):
            x = np.float64(pts[i, a])
            lo[a] = min(lo[a], x)
            hi[a] = max(hi[a], x)
    span = np.floor((hi - lo) / voxel) + 3
    while span[0] * span[1] * span[2] > 2.0**62:                   # linear voxel keys must fit int64
        voxel *= 2
        span = np.floor((hi - lo) / voxel) + 3
    cell = np.empty((p, 3), np.int64)
    top1 = top2 = 0
    for i in range(p):
        for a in range(3):
            cell[i, a] = np.int64(np.floor((np.float64(pts[i, a]) - lo[a]) / voxel)) + 1  # >= 1: neighbours >= 0
        top1 = max(top1, cell[i, 1])
        top2 = max(top2, cell[i, 2])
    d1, d2 = top1 + 2, top2 + 2
    bits = 4                                                         # a table at most half full
    while (1 << bits) < 2 * p:
        bits += 1
    mask = (1 << bits) - 1
    shift = np.uint64(64 - bits)
    slot_key = np.full(mask + 1, -1, np.int64)                       # keys are >= 0: -1 = empty
    slot_id = np.empty(mask + 1, np.int64)
    vox = np.empty(p, np.int64)                                      # [P] occupied voxel of each point
    ukey = np.empty(p, np.int64)                                     # [V] key of each occupied voxel
    v = 0
    for i in range(p):
        key = (cell[i, 0] * d1 + cell[i, 1]) * d2 + cell[i, 2]
        h = _slot(slot_key, key, shift, mask)
        if slot_key[h] == -1:
            slot_key[h] = key
            slot_id[h] = v
            ukey[v] = key
            v += 1
        vox[i] = slot_id[h]
    parent = np.arange(v)                                            # union-find; a root is its set's smallest id
    for u in range(v):
        for di in range(2):
            for dj in range(-1, 2):
                for dk in range(-1, 2):
                    if di == 0 and (dj < 0 or (dj == 0 and dk < 1)):
                        continue                                     # 13 of the 26 offsets, the others' opposites
                    h = _slot(slot_key, ukey[u] + (di * d1 + dj) * d2 + dk, shift, mask)
                    if slot_key[h] == -1:
                        continue
                    a, b = _root(parent, u), _root(parent, slot_id[h])
                    if a != b:
                        parent[max(a, b)] = min(a, b)
    label = np.empty(v, np.int64)
    n = 0
    for u in range(v):                                               # roots first appear at their smallest member
        r = u
        while parent[r] != r:
            r = parent[r]
        if r == u:
            label[u] = n
            n += 1
        else:
            label[u] = label[r]
    first = np.full(n, np.iinfo(np.int64).max)                       # [C] each component's smallest voxel key
    for u in range(v):
        first[label[u]] = min(first[label[u]], ukey[u])
    count = np.zeros(n, np.int64)
    total = np.zeros(n)
    cmin = np.full((n, 3), np.inf)
    cmax = np.full((n, 3), -np.inf)
    for i in range(p):                                               # in point order, as np.bincount sums
        c = label[vox[i]]
        count[c] += 1
        total[c] += np.float64(val[i])
        for a in range(3):
            x = np.float64(pts[i, a])
            cmin[c, a] = min(cmin[c, a], x)
            cmax[c, a] = max(cmax[c, a], x)
    keep = np.empty(min(n_boxes, n), np.int64)                       # the best, kept sorted by insertion
    b = 0
    for c in range(n):
        if count[c] < min_count:
            continue
        j = b
        while j > 0 and _ranks_before(total[c], first[c], total[keep[j - 1]], first[keep[j - 1]]):
            if j < len(keep):
                keep[j] = keep[j - 1]
            j -= 1
        if j < len(keep):
            keep[j] = c
        b = min(b + 1, len(keep))
    keep = keep[:b]
    return cmin[keep], cmax[keep], total[keep] / count[keep], count[keep]


@njit(inline="always")
def _ranks_before(t1, k1, t2, k2):  # pragma: no cover - compiled
    """Summed score ``t1`` descending (NaN, from +inf + -inf, last), then smallest voxel key ``k1`` first."""
    if t1 != t1:
        return t2 != t2 and k1 < k2
    return t2 != t2 or t1 > t2 or (t1 == t2 and k1 < k2)
