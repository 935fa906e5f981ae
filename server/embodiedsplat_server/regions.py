"""Best-scoring Gaussians and 3D boxes of the best-matching regions of per-Gaussian scores.

Ranking is a total order: score descending, then Gaussian index ascending. So the best ``k`` rows
are the first ``k`` of the best ``K >= k`` rows, and an answer does not depend on how many rows
were selected nor on which other queries shared the scoring pass (see ``batching.py``).

Boxes: the best ``1 - BOX_QUANTILE`` of the positively scoring Gaussians (at least ``BOX_MIN_COUNT``,
at most ``BOX_MAX_POINTS``) are voxelised at ``BOX_VOXEL`` metres (on a map of at least
``2 * SAMPLE_ROWS`` Gaussians the positive count is estimated from the strided sample of rows,
:func:`positive_count`, so that the best rows can be found without scoring every row); the 26-connected components of the
occupied voxels (found on the occupied voxels only, no dense grid) with at least ``BOX_MIN_COUNT``
Gaussians are the regions, ranked by summed score.
"""

from __future__ import annotations

import threading

import numpy as np
import torch
from numba import njit

BOX_QUANTILE = 0.98
BOX_MAX_POINTS = 5_000
BOX_MIN_COUNT = 10
BOX_VOXEL = 0.05
SAMPLE_ROWS = 1 << 14
"""Rows of the strided sample that sets the per-column candidate thresholds on CPU."""

# 13 of the 26 neighbour offsets; the other 13 are their opposites (the voxel graph is undirected)
_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) > (0, 0, 0)], dtype=np.int64)


def candidate_count(n_pos: int, quantile: float = BOX_QUANTILE, min_count: int = BOX_MIN_COUNT,
                    max_points: int = BOX_MAX_POINTS) -> int:
    """How many of the best-scoring Gaussians are box candidates, given ``n_pos`` positive scores (0 = none)."""
    if n_pos < min_count:
        return 0
    return min(max(min_count, int(np.ceil((1.0 - quantile) * n_pos))), max_points, n_pos)


def sample_step(m: int) -> int:
    """Stride of the row sample (rows 0, step, 2 step, ...) of an ``m``-row map; < 2: no sample."""
    return int(m) // SAMPLE_ROWS


def positive_count(sample: np.ndarray | torch.Tensor, m: int) -> torch.Tensor:
    """[Q] int64 estimated positive scores per column of an ``m``-row map from ``sample`` [n, Q], its
    rows 0, step, 2 step, ...: ``round(positives * m / n)`` in integers (the same on every path), on
    the device of ``sample``."""
    t = torch.as_tensor(sample)
    n = max(int(t.shape[0]), 1)
    return ((t > 0).sum(0).to(torch.int64) * int(m) + n // 2) // n


def select_top(scores: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The best ``k`` rows of every column of ``scores`` [M, Q] float32 (score desc, index asc).

    Returns ``rows`` [Q, k'] int64, ``vals`` [Q, k'] float32 (k' = min(k, M), ranked) and ``n_pos`` [Q]
    int64 (positive scores per column: exact below ``2 * SAMPLE_ROWS`` rows, else estimated from the
    rows 0, step, 2 step, ... by :func:`positive_count`), on the device of ``scores``. CPU: a
    :class:`RowSelector` pass; other devices: :func:`select_top_reference`.
    """
    if scores.ndim != 2:
        raise ValueError(f"scores must be [M, Q], got {tuple(scores.shape)}")
    if scores.device.type != "cpu":
        return select_top_reference(scores, k)
    s = np.ascontiguousarray(scores.detach().numpy(), dtype=np.float32)
    m = s.shape[0]
    step = sample_step(m)
    sample = s[::step] if step >= 2 else None
    sel = RowSelector(m, k, thresholds(sample, step, k, s.shape[1]))
    sel.feed(s, 0)
    rows, vals, n_pos = sel.result(lambda c: s[:, c])
    if sample is not None:
        n_pos = positive_count(sample, m)
    return rows, vals, n_pos


def sample_rank(k: int, step: int, n_sample: int) -> int:
    """Rank r in the sample (rows 0, step, 2 step, ...) of the threshold for the best ``k`` rows.

    The sample rows among the best k of the map number ~ Binomial(n_sample, k / M), mean k / step: r is
    that mean plus 4 standard deviations plus 8, so that a threshold too high (fewer than k rows kept,
    then a full rescan of that column) is rare, while ~r * step rows, not many more, are kept.
    """
    mean = k / step
    return int(min(n_sample, np.ceil(mean + 4.0 * np.sqrt(mean)) + 8))


def thresholds(sample: np.ndarray | None, step: int, k: int, q: int) -> np.ndarray:
    """Per-column thresholds [Q] float32 with somewhat more than k rows above them (:func:`sample_rank`),
    from ``sample`` = rows 0, step, 2 step... of the scores (None: -inf, every row is a candidate)."""
    thr = np.full(q, -np.inf, np.float32)
    if sample is None or step < 2 or k <= 0 or len(sample) == 0:
        return thr
    sample = np.ascontiguousarray(np.asarray(sample, np.float32).T)  # [Q, S]
    r = sample_rank(k, step, sample.shape[1])
    return np.partition(sample, sample.shape[1] - r, axis=1)[:, sample.shape[1] - r].astype(np.float32)


class RowSelector:
    """:func:`select_top` over score rows fed in order, chunk by chunk (CPU, numpy / numba).

    Rows scoring at least the column's threshold are kept (one scan per chunk, which also counts the
    positive scores); :meth:`result` ranks them. Exact whatever the thresholds: a column with fewer
    than ``k`` kept rows, or more than the buffer holds, is ranked over all its rows (``column(c)``).
    """

    def __init__(self, m: int, k: int, thr: np.ndarray):
        self.m, self.k = int(m), min(int(k), int(m))
        self.thr = np.asarray(thr, np.float32)
        q = len(self.thr)
        self.cap = self.m if np.isinf(self.thr).all() else min(self.m, 4 * self.k + 4096)
        self.cand = np.empty((q, self.cap), np.int64)          # [Q, cap] kept rows, ascending
        self.cand_val = np.empty((q, self.cap), np.float32)    # [Q, cap] their scores
        self.n_cand = np.zeros(q, np.int64)
        self.n_pos = np.zeros(q, np.int64)

    def feed(self, s: np.ndarray, r0: int) -> None:
        """Score rows ``r0 .. r0 + len(s)`` ([n, Q] float32 C-contiguous), after all rows before them."""
        _scan(s, self.thr, r0, self.cand, self.cand_val, self.n_cand, self.n_pos)

    def feed_selected(self, rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, n_pos: np.ndarray) -> None:
        """The entries at or above the thresholds of some score rows, as
        ``kernels.sparse_weighted_sum_select`` returns them (row-major, rows after all rows fed before;
        ``n_pos`` [Q] their positive counts): the same state as :meth:`feed` of those rows."""
        _feed_coo(rows, cols, vals, self.cand, self.cand_val, self.n_cand)
        self.n_pos += n_pos

    @classmethod
    def merge(cls, parts: list[RowSelector]) -> RowSelector:
        """One selector from ``parts`` (same ``m``, ``k`` and thresholds) fed disjoint sets of rows in any
        order: the kept rows of each column in ascending order, as if one selector had been fed all rows."""
        if len(parts) == 1:
            return parts[0]
        first = parts[0]
        out = cls(first.m, first.k, first.thr)
        out.n_pos = sum(p.n_pos for p in parts)
        out.n_cand = sum(p.n_cand for p in parts)
        for c in range(len(out.thr)):                           # Q columns
            n = out.n_cand[c]
            if n > out.cap:                                     # ranked over all rows anyway (result)
                continue
            rows = np.concatenate([p.cand[c, :p.n_cand[c]] for p in parts])
            vals = np.concatenate([p.cand_val[c, :p.n_cand[c]] for p in parts])
            order = np.argsort(rows, kind="stable")
            out.cand[c, :n], out.cand_val[c, :n] = rows[order], vals[order]
        return out

    def result(self, column, threads: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Ranked (rows [Q, k], vals [Q, k], n_pos [Q]); ``column(c)`` gives all M scores of column c
        when its kept rows cannot be used. The columns are ranked by ``threads`` threads (nogil)."""
        q, k = len(self.thr), self.k
        rows = np.empty((q, k), np.int64)
        vals = np.empty((q, k), np.float32)
        ok = [c for c in range(q) if k <= self.n_cand[c] <= self.cap]
        todo = iter(ok)
        take = threading.Lock()

        def rank() -> None:                                     # Q columns, not a loop over Gaussians
            while True:
                with take:
                    c = next(todo, None)
                if c is None:
                    return
                n = self.n_cand[c]
                rows[c], vals[c] = _ranked(self.cand[c, :n], self.cand_val[c, :n], k)

        helpers = [threading.Thread(target=rank, daemon=True) for _ in range(min(threads, len(ok)) - 1)]
        for t in helpers:
            t.start()
        rank()
        for t in helpers:
            t.join()
        for c in sorted(set(range(q)) - set(ok)):               # the thresholds misled: every row
            rows[c], vals[c] = _ranked(np.arange(self.m, dtype=np.int64),
                                       np.ascontiguousarray(column(c), dtype=np.float32), k)
        return torch.from_numpy(rows), torch.from_numpy(vals), torch.from_numpy(self.n_pos.copy())


def select_top_reference(scores: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`select_top` with torch only (any device): one ``topk`` over [M, Q] int64 keys built from
    the order-preserving bits of each score (high 32 bits) and the reversed row index (low 32 bits)."""
    m = scores.shape[0]
    k = min(int(k), m)
    bits = (scores.float() + 0.0).contiguous().view(torch.int32)    # + 0.0: -0.0 ranks as 0.0
    key = (bits ^ ((bits >> 31) & 0x7FFFFFFF)).to(torch.int64) << 32
    key |= (m - 1 - torch.arange(m, device=scores.device, dtype=torch.int64))[:, None]
    top = torch.topk(key, k, dim=0).values                           # [k, Q] ranked
    rows = (m - 1) - (top & 0xFFFFFFFF)
    vals = torch.gather(scores.float(), 0, rows)
    step = sample_step(m)
    n_pos = positive_count(scores[::step], m) if step >= 2 else (scores > 0).sum(0)  # as select_top
    return rows.T.contiguous(), vals.T.contiguous(), n_pos


@njit(cache=True, nogil=True)
def _ranked(cand, v, k):  # pragma: no cover - compiled
    """The best ``k`` of candidate rows ``cand`` [C] (ascending) with scores ``v`` [C], ranked."""
    n = len(v)
    if n > k:
        kth = np.partition(v, n - k)[n - k] if k > 0 else np.float32(np.inf)  # the k-th largest value
        ties = k - np.sum(v > kth)                                   # how many of the ties are kept
        keep = np.empty(k, np.int64)
        t = 0
        for i in range(n):  # in index order, so the lowest-index ties are kept
            if v[i] > kth or (v[i] == kth and ties > 0):
                ties -= v[i] == kth
                keep[t] = i
                t += 1
        cand, v = cand[keep], v[keep]
    order = np.argsort(-v, kind="mergesort")                         # stable: ties stay in index order
    return cand[order], v[order]


@njit(cache=True, nogil=True)
def _scan(s, thr, r0, cand, cand_val, n_cand, n_pos):  # pragma: no cover - compiled
    """Rows ``r0 + i`` with ``s[i, c] >= thr[c]`` into ``cand[c]`` / ``cand_val[c]`` while they fit
    (``n_cand`` counts them all), and the positive scores per column into ``n_pos``."""
    cap = cand.shape[1]
    q = s.shape[1]
    pos = np.zeros(q, np.int64)
    nc = n_cand.copy()
    for i in range(s.shape[0]):
        hit = False
        for c in range(q):  # branch-free pass (vectorised); most rows keep nothing
            v = s[i, c]
            pos[c] += v > 0
            hit |= v >= thr[c]
        if hit:
            for c in range(q):
                v = s[i, c]
                if v >= thr[c]:
                    j = nc[c]
                    if j < cap:
                        cand[c, j] = r0 + i
                        cand_val[c, j] = v
                    nc[c] = j + 1
    n_pos += pos
    n_cand[:] = nc


@njit(cache=True, nogil=True)
def _components(ukey, offsets):  # pragma: no cover - compiled
    """Connected components of the occupied voxels ``ukey`` [V] (sorted linear keys) under the key
    ``offsets`` [13] of half the 26 neighbours (union-find) -> (count, label [V] in 0..count-1)."""
    v = len(ukey)
    parent = np.arange(v)
    for d in offsets:
        j = 0
        for i in range(v):                 # keys ascend, so the neighbour's position only moves on
            target = ukey[i] + d
            while j < v and ukey[j] < target:
                j += 1
            if j < v and ukey[j] == target:
                a, b = i, j
                while parent[a] != a:      # find with path halving
                    parent[a] = parent[parent[a]]
                    a = parent[a]
                while parent[b] != b:
                    parent[b] = parent[parent[b]]
                    b = parent[b]
                if a != b:
                    parent[max(a, b)] = min(a, b)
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
    """Boxes of the best-matching regions of one query: ``means`` [M, 3], ``scores`` [M] (see the module doc)."""
    if n_boxes <= 0 or scores.numel() == 0:
        return []
    rows, vals, n_pos = select_top(scores.reshape(-1, 1), BOX_MAX_POINTS)
    k = candidate_count(int(n_pos[0]))
    idx = rows[0, :k].to(means.device)
    return boxes_of_points(means[idx].cpu().numpy(), vals[0, :k].cpu().numpy(), n_boxes)


def boxes_of_points(pts: np.ndarray, val: np.ndarray, n_boxes: int = 3, voxel: float = BOX_VOXEL,
                    min_count: int = BOX_MIN_COUNT) -> list[dict]:
    """Boxes of the 26-connected regions of candidate points ``pts`` [P, 3] with scores ``val`` [P].

    Returns up to ``n_boxes`` dicts (min, max, center, score = mean, count), best summed score first.
    The work is one compiled call that releases the GIL (:func:`_boxes`), so the answers of one
    batch are built on all cores at once.
    """
    pts = np.ascontiguousarray(pts, np.float64).reshape(-1, 3)
    val = np.ascontiguousarray(val, np.float64).reshape(-1)
    if n_boxes <= 0 or len(pts) < min_count:
        return []
    bmin, bmax, score, count = _boxes(pts, val, int(n_boxes), float(voxel), int(min_count), _OFFSETS)
    center = (bmin + bmax) / 2
    return [{"min": lo, "max": hi, "center": c, "score": s, "count": n}
            for lo, hi, c, s, n in zip(bmin.round(4).tolist(), bmax.round(4).tolist(), center.round(4).tolist(),
                                       score.tolist(), count.tolist(), strict=True)]


@njit(cache=True, nogil=True)
def _boxes(pts, val, n_boxes, voxel, min_count, offsets):  # pragma: no cover - compiled
    """:func:`boxes_of_points` on ``pts`` [P, 3] float64, ``val`` [P] float64 (P >= 1) -> the best
    ``n_boxes`` regions' (min [B, 3], max [B, 3], mean score [B], count [B])."""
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
    key = (cell[:, 0] * d1 + cell[:, 1]) * d2 + cell[:, 2]
    order = np.argsort(key)                                          # equal keys in any order: one voxel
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


@njit(cache=True, nogil=True)
def _feed_coo(rows, cols, vals, cand, cand_val, n_cand):  # pragma: no cover - compiled
    """Entries (rows[i], cols[i], vals[i]) into ``cand[c]`` / ``cand_val[c]`` while they fit, as _scan."""
    cap = cand.shape[1]
    for i in range(len(rows)):
        c = cols[i]
        j = n_cand[c]
        if j < cap:
            cand[c, j] = rows[i]
            cand_val[c, j] = vals[i]
        n_cand[c] = j + 1
