"""Ranked row selection of per-Gaussian scores: the best ``k`` rows of every column, exactly.

Ranking is a total order: score descending, then Gaussian index ascending (``-0.0`` ranks as
``0.0``). So the best ``k`` rows are the first ``k`` of the best ``K >= k`` rows, and an answer
does not depend on how many rows were selected nor on which other queries shared the scoring pass.

On CPU the selection never sorts a whole column: per-column thresholds come from a strided sample
of the rows (rows ``0, step, 2 step, ...``, :func:`sample_step`, :func:`thresholds`), the rows at or
above them are kept by one scan (:class:`RowSelector`) and only those are ranked; a column whose
threshold misled (fewer than ``k`` rows kept, or more than the buffer holds) is ranked over all
its rows, so the answer is exact whatever the sample. ``n_pos`` (positively scoring Gaussians per
column) is exact below ``2 * SAMPLE_ROWS`` rows and estimated from the sample above
(:func:`positive_count`: the same integer on every path).
"""

from __future__ import annotations

import threading

import numpy as np
import torch
from numba import njit

from ..errors import SearchError

SAMPLE_ROWS = 1 << 14
"""Rows of the strided sample that sets the per-column candidate thresholds on CPU."""


def sample_step(m: int) -> int:
    """Stride of the row sample (rows 0, step, 2 step, ...) of an ``m``-row map; < 2: no sample."""
    return int(m) // SAMPLE_ROWS


def positive_count(sample: np.ndarray | torch.Tensor, m: int) -> torch.Tensor:
    """[Q] int64 estimated positive scores per column of an ``m``-row map from ``sample`` [n, Q], its
    rows 0, step, 2 step, ...: ``round(positives * m / n)`` in integers (the same on every path), on
    the device of ``sample``. A numpy ``sample`` is counted in numpy: a torch reduction of this size
    goes parallel, and in a thread whose OpenMP count a numba kernel raised to every core (a server's
    request thread) it cost ~25 ms of CPU, and ~3x that in wall time on a busy 2-core machine, against
    ~1 ms (docs/performance.md, Session 8: realistic queries)."""
    if isinstance(sample, np.ndarray):
        n = max(int(sample.shape[0]), 1)
        pos = np.count_nonzero(sample > 0, axis=0).astype(np.int64).reshape(-1)
        return torch.from_numpy((pos * int(m) + n // 2) // n)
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
    _check_scores(scores)
    k = check_k(k)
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


def check_k(k, field: str = "k") -> int:
    """``k`` as a non-negative Python int (bools and fractions refused), else :class:`SearchError`."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or int(k) < 0:
        raise SearchError(field, f"got {k!r}, expected an integer >= 0")
    return int(k)


def _check_scores(scores) -> None:
    if not isinstance(scores, torch.Tensor) or scores.ndim != 2 or not scores.dtype.is_floating_point:
        got = (tuple(scores.shape), scores.dtype) if isinstance(scores, torch.Tensor) else type(scores).__name__
        raise SearchError("scores", f"got {got}, expected a [M, Q] floating torch.Tensor")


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
                rows[c], vals[c] = ranked(self.cand[c, :n], self.cand_val[c, :n], k)

        helpers = [threading.Thread(target=rank, daemon=True) for _ in range(min(threads, len(ok)) - 1)]
        for t in helpers:
            t.start()
        rank()
        for t in helpers:
            t.join()
        for c in sorted(set(range(q)) - set(ok)):               # the thresholds misled: every row
            rows[c], vals[c] = ranked(np.arange(self.m, dtype=np.int64),
                                       np.ascontiguousarray(column(c), dtype=np.float32), k)
        return torch.from_numpy(rows), torch.from_numpy(vals), torch.from_numpy(self.n_pos.copy())


def select_top_reference(scores: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`select_top` with torch only (any device): one ``topk`` over [M, Q] int64 keys built from
    the order-preserving bits of each score (high 32 bits) and the reversed row index (low 32 bits)."""
    _check_scores(scores)
    m = scores.shape[0]
    check_k(k)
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


def ranked(cand: np.ndarray, v: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The best ``k`` of candidate rows ``cand`` [C] int64 (ascending) with scores ``v`` [C] float32, ranked
    (score descending, then row ascending; ``-0.0`` ties with ``0.0``): (rows [k'], scores [k']), k' = min(k, C).

    One int64 key per candidate, the order-preserving bits of its score reversed (high 32 bits) over its
    position (low 32 bits), then numpy's partition and sort of the keys (SIMD, and they release the GIL): 0.10
    against 0.65 ms for a compiled partition + stable sort (:func:`_ranked`) of 5,000 of ~8,000 candidates.
    The same rows and score bits as :func:`_ranked`, which takes scores with a NaN (unordered) or more than
    2^32 candidates."""
    n = len(v)
    if n >= 1 << 32 or np.isnan(v).any():
        return _ranked(cand, v, k)
    bits = (v + np.float32(0.0)).view(np.int32)                     # + 0.0: -0.0 ranks as 0.0
    ordered = bits ^ ((bits >> 31) & np.int32(0x7FFFFFFF))           # signed order of the float order
    key = ((~ordered).astype(np.int64) << 32) | np.arange(n, dtype=np.int64)   # ascending = best first
    k = min(int(k), n)
    if k < n:
        key = np.partition(key, k - 1)[:k] if k > 0 else key[:0]
    key.sort()
    at = key & np.int64(0xFFFFFFFF)
    return cand[at], v[at]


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
