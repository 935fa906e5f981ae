"""Inverted index of the sparse coefficient field: codebook entry -> the Gaussians holding it.

A Gaussian's score is the renormalised weighted mean of its live slots' entry similarities
(``kernels`` module doc), so it never exceeds the largest of them. A Gaussian can therefore reach
a column's threshold only if one of its live entries does: the rows worth scoring for a batch are
the union of the postings of its "hot" entries (similarity >= threshold, less a rounding margin).
On a map of many instances that is a small part of the map; scoring only those rows keeps exactly
the rows a full pass keeps (see :func:`.topk.score_and_select`).

The index is built in O(M S) by a counting sort and is valid for one map revision
(``OnlineMapper.revision``); :class:`.topk.SearchCache` keys it on that and drops it when the map changed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numba import njit

from ..errors import SearchError

HOT_MARGIN = 1e-5
"""Entries within this of a threshold count as hot: the weighted mean of values <= x can exceed x by
float32 rounding (a few ulps of |x| <= 1), and a superset of the rows is always safe."""


@dataclass(frozen=True)
class EntryIndex:
    """``rows[offsets[e]:offsets[e + 1]]``: the Gaussians (ascending) with a live slot on entry ``e``."""

    offsets: np.ndarray   # [K + 1] int64
    rows: np.ndarray      # [N] int32, N = live slots
    num_rows: int         # M

    @classmethod
    def build(cls, sem_idx: torch.Tensor, sem_w: torch.Tensor, num_entries: int) -> EntryIndex | None:
        """Index of ``sem_idx`` [M, S] int32 with weights ``sem_w`` [M, S] (live iff > 0), CPU.

        Returns None when some live slot names an entry outside ``[0, num_entries)`` (the full
        scoring pass then reports it).
        """
        for name, t in (("sem_idx", sem_idx), ("sem_w", sem_w)):
            if not isinstance(t, torch.Tensor) or t.ndim != 2 or t.device.type != "cpu":
                got = (tuple(t.shape), str(t.device)) if isinstance(t, torch.Tensor) else type(t).__name__
                raise SearchError(name, f"got {got}, expected a [M, S] CPU torch.Tensor")
        if sem_w.shape != sem_idx.shape or sem_idx.dtype not in (torch.int16, torch.int32, torch.int64):
            raise SearchError("sem_w", f"sem_idx {tuple(sem_idx.shape)} {sem_idx.dtype} and sem_w {tuple(sem_w.shape)}: "
                              f"expected [M, S] integer ids and [M, S] weights alike")
        live = (sem_w > 0).numpy()
        idx = np.ascontiguousarray(sem_idx.numpy(), dtype=np.int32)
        offsets, rows, bad = _build(idx, live, int(num_entries))
        if bad:
            return None
        return cls(offsets, rows, int(sem_idx.shape[0]))

    @property
    def nbytes(self) -> int:
        """Memory of the index (postings and offsets)."""
        return int(self.rows.nbytes + self.offsets.nbytes)

    def candidates(self, entry: np.ndarray, thr: np.ndarray, limit: int) -> np.ndarray | None:
        """Rows [C] int64 (ascending) holding a live entry ``e`` with ``entry[e, q] >= thr[q] - HOT_MARGIN``
        for some column ``q``; None when there would be more than ``limit`` of them.

        ``entry`` [K, Q] float32 per-entry similarities, ``thr`` [Q] float32 thresholds.
        """
        entry = np.ascontiguousarray(entry, np.float32)
        if entry.shape[0] != len(self.offsets) - 1:
            raise SearchError("entry", f"the table has {entry.shape[0]} rows, the index {len(self.offsets) - 1} entries")
        if entry.ndim != 2 or np.shape(thr) != (entry.shape[1],):
            raise SearchError("thr", f"got {np.shape(thr)} thresholds for a [K, Q] = {entry.shape} table, expected [Q]")
        hot = np.asarray(thr, np.float32) - np.float32(HOT_MARGIN)
        return _candidates(self.offsets, self.rows, entry, hot, self.num_rows, int(limit))


@njit(cache=True, nogil=True)
def _build(idx, live, k):  # pragma: no cover - compiled
    m, s = idx.shape
    counts = np.zeros(k + 1, np.int64)
    bad = 0
    for i in range(m):
        for j in range(s):
            if live[i, j]:
                e = idx[i, j]
                if e < 0 or e >= k:
                    bad += 1
                else:
                    counts[e + 1] += 1
    offsets = np.cumsum(counts)
    rows = np.empty(offsets[k], np.int32)
    fill = offsets[:k].copy()
    if bad:
        return offsets, rows, bad
    for i in range(m):  # rows in ascending order: every posting list comes out sorted
        for j in range(s):
            if live[i, j]:
                e = idx[i, j]
                rows[fill[e]] = i
                fill[e] += 1
    return offsets, rows, bad


@njit(cache=True, nogil=True)
def _candidates(offsets, rows, entry, hot, m, limit):  # pragma: no cover - compiled
    k, q = entry.shape
    mark = np.zeros(m, np.uint8)
    n = 0
    for e in range(k):
        is_hot = False
        for c in range(q):
            if entry[e, c] >= hot[c]:
                is_hot = True
                break
        if not is_hot:
            continue
        for p in range(offsets[e], offsets[e + 1]):
            r = rows[p]
            if mark[r] == 0:
                mark[r] = 1
                n += 1
        if n > limit:
            return None
    out = np.empty(n, np.int64)
    t = 0
    for r in range(m):
        if mark[r]:
            out[t] = r
            t += 1
    return out
