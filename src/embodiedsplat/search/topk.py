"""Exact top-k search of a map's Gaussians for query embeddings, pruned where it can be.

:func:`search` returns, for each query, the ``k`` best Gaussians (score descending, then Gaussian
id ascending), their centres, the positive count and optionally the region boxes. The scores are
the engine's own (``OnlineMapper.query``, the same bits); only how the best rows are found differs:

* CPU, sparse mode: the [M, Q] scores are never materialised. Per-query thresholds come from a
  strided row sample (:mod:`.select`); the fused score-and-threshold kernel
  (``kernels.sparse_weighted_sum_select``) keeps the entries at or above them, on ``workers``
  threads over disjoint row ranges; with an :class:`~.entry_index.EntryIndex` only the rows that
  can reach a threshold are scored. A threshold that misleads costs a rescan of that column, never
  a different answer.
* elsewhere (dense mode, GPU, a map without codebook): ``query(emb)`` then :func:`.select.select_top`.

:class:`SearchCache` holds what is derived from one map revision (the codebook as eq. 7 reads it:
float32, or the map's own float16 tensor, no copy; the entry index) and the policy of when an index is worth building.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import NamedTuple

import numba
import numpy as np
import torch

from .. import kernels, semantics
from ..errors import SearchError
from ..packed_codebook import PackedCodebook
from .boxes import BOX_MAX_POINTS, boxes_of_points, candidate_count
from .entry_index import EntryIndex
from .select import RowSelector, check_k, positive_count, sample_rank, sample_step, select_top, thresholds

CHUNK_ROWS = 1 << 15
"""Rows scored per kernel call when not fused: the [CHUNK_ROWS, Q] score block stays in cache for the scan."""
SCORE_WORKERS = 2
"""Threads that score a call's row blocks (the caller and helpers, each taking the next block as it is
done, with one numba thread each, so a busy core only slows its own share; 1 = the caller alone)."""
MIN_ROWS_PER_WORKER = 1 << 14
"""A helper thread only for at least this many rows to score each: below, starting and joining it
costs more than it saves (a lone query on a pruned map scores ~10k rows)."""
FUSED_SELECT = True
"""Score and threshold in one pass (``kernels.sparse_weighted_sum_select``: no [CHUNK_ROWS, Q] block
is written and scanned again); False = ``sparse_weighted_sum`` into a block, then ``RowSelector.feed``."""
PRUNE_MAX_FRACTION = 0.5
"""With an :class:`EntryIndex`, only the rows holding a hot entry are scored, unless they are more
than this fraction of the map (then a full pass is as cheap)."""
INDEX_EVIDENCE = 8
"""Searches an index serves (over one or more map revisions) before its usefulness is judged: if none
of them pruned, it is dropped and none is built for the next INDEX_PAUSE map revisions (its memory,
build and candidate check would cost for nothing), then it is tried again."""
INDEX_PAUSE = 16
MAX_QUERIES = 4096
"""Query embeddings per call at most (each is a column of every per-row buffer)."""


class TopK(NamedTuple):
    """What :func:`search` (and ``OnlineMapper.top_k``) returns; tensors on the map's device."""

    rows: torch.Tensor           # [Q, k'] int64 Gaussian ids, ranked (k' = min(k, M))
    scores: torch.Tensor         # [Q, k'] float32 their scores (as OnlineMapper.query computes them)
    xyz: torch.Tensor            # [Q, k', 3] float32 their centres
    n_pos: torch.Tensor          # [Q] int64 positively scoring Gaussians (estimated on large maps)
    boxes: list                  # [Q] lists of region boxes (dicts), empty lists when boxes = 0
    num_gaussians: int           # M
    rows_scored: int             # rows the scoring pass evaluated (< M: the entry index pruned)
    timings_ms: dict             # "index" (derived data), "score_select", "gather", "boxes"


class SearchCache:
    """Derived search data of one map, valid for one map revision, and the index policy.

    Keyed by ``(revision, M, K)``: a new key drops everything derived before. A float32 codebook
    copy (only for codebooks neither float32, float16 nor packed) is made at the first search of a revision, the entry index at its second (a map that
    changes between every search, as during fast ingest, never pays for an index). An index that
    pruned nothing in ``INDEX_EVIDENCE`` searches is dropped and not rebuilt for ``INDEX_PAUSE``
    revisions. Not thread-safe: one caller at a time (the one that holds the map still).
    """

    def __init__(self) -> None:
        self.key: tuple | None = None
        self.index: EntryIndex | None = None
        self.codebook: torch.Tensor | None = None   # [K, D] float32 or float16 (the map's own tensor unless
                                                    # it was another dtype or not contiguous)
        self._copied = False
        self._uses = self._prunes = 0               # searches the current index served / pruned
        self._pause = 0                             # map revisions left without an index
        self._wanted = False                        # build one at the next search on the same revision

    @property
    def nbytes(self) -> int:
        """Memory held: the entry index and the float32 codebook copy (0 when no copy was made)."""
        out = 0 if self.index is None else self.index.nbytes
        if self.codebook is not None and self._copied:
            out += self.codebook.numel() * self.codebook.element_size()
        return out

    def prepare(self, g, revision: int, use_index: bool = True,
                dense: bool | None = None) -> tuple[EntryIndex | None, torch.Tensor | None]:
        """(index or None, float32 codebook) of the map ``g`` (a ``GaussianView``) at ``revision``;
        (None, None) where they do not apply (dense mode, not on CPU, no codebook)."""
        if not _cpu_sparse(g, dense):
            return None, None
        key = (int(revision), int(g.sem_idx.shape[0]), int(g.codebook.shape[0]))
        if self.key != key:
            self._wanted = self._pause == 0
            self._pause = max(0, self._pause - 1)
            # float16 on CPU stays as it is: eq. 7 reads it without a copy (semantics.entry_similarity)
            if isinstance(g.codebook, PackedCodebook):      # read in place by packed_codebook.cosines
                codebook, self._copied = g.codebook, False
            else:
                codebook = g.codebook.contiguous() if g.codebook.dtype == torch.float16 else g.codebook.float().contiguous()
                self._copied = codebook.data_ptr() != g.codebook.data_ptr()
            self.key, self.index, self.codebook = key, None, codebook
        elif self._wanted and use_index:  # the same map as the last search: worth an index now
            self._wanted = False
            self.index = EntryIndex.build(g.sem_idx, g.sem_w, key[2])
        return (self.index if use_index else None), self.codebook

    def judge(self, pruned: bool) -> None:
        """Count a search the index served; after INDEX_EVIDENCE of them (over one or more revisions)
        with none pruned, drop it (its memory too) and build none for INDEX_PAUSE map revisions."""
        self._uses += 1
        self._prunes += bool(pruned)
        if self._uses < INDEX_EVIDENCE:
            return
        if self._prunes == 0:            # this map's queries cover it: the index costs for nothing
            self._pause = INDEX_PAUSE
            self.index = None
        self._uses = self._prunes = 0


def search(g, embeddings: torch.Tensor, k: int, *, revision: int | None = None, cache: SearchCache | None = None,
           query: Callable[[torch.Tensor], torch.Tensor] | None = None, boxes: int = 0, use_index: bool = True,
           workers: int = SCORE_WORKERS, dense: bool | None = None) -> TopK:
    """The best ``k`` Gaussians of map ``g`` for each query embedding (exact), see the module doc.

    Args:
        g: the map's ``GaussianView`` (``means``, ``sem_idx``, ``sem_w``, ``codebook``, ``features``).
        embeddings: [Q, D] (or [D], one query) float query vectors (normalised here), finite.
        k: ranked rows per query (>= 0; more than M gives M).
        revision: the map's revision; with ``cache``, derived data is reused while it is unchanged.
        cache: a :class:`SearchCache` for this map (None: nothing is cached, no entry index).
        query: ``[Q, D] -> [M, Q]`` scores (``OnlineMapper.query``) for the paths that materialise
            them; None: the sparse codebook similarity of ``g`` (dense maps need ``query``).
        boxes: region boxes per query (0 = none; they need the best ``BOX_MAX_POINTS`` rows).
        use_index: allow the entry index (answers are the same without it).
        workers: scoring threads on CPU.
        dense: the map scores from per-Gaussian features (``semantic_mode="dense"``: ``query`` is
            used); None: dense iff ``g.features`` is not None.

    Returns:
        :class:`TopK`. Ranking: score descending, then Gaussian id ascending. A lone query is scored
        as two identical columns, so that its scores are those of ``query`` on any batch of >= 2 rows
        (the one-column kernel rounds differently), whatever it is searched with.
    """
    emb = _check_embeddings(embeddings)
    k = check_k(k)
    n_boxes = check_k(boxes, "boxes")
    q = int(emb.shape[0])
    if len(emb) == 1:
        emb = emb.expand(2, -1)                                       # the multi-column kernel, as in batches
    k_sel = max(k, BOX_MAX_POINTS if n_boxes else 0)
    t0 = time.perf_counter()
    index, codebook = None, None
    if cache is not None and revision is not None:
        index, codebook = cache.prepare(g, revision, use_index, dense)
    t1 = time.perf_counter()
    rows, vals, n_pos, m, scored = score_and_select(g, emb, k_sel, query=query, workers=workers, index=index,
                                                    codebook=codebook, return_scored=True, dense=dense)
    t2 = time.perf_counter()
    if index is not None:
        cache.judge(scored < m)
    rows, vals, n_pos = rows[:q], vals[:q], n_pos[:q]
    xyz = _centres(g.means, rows)
    t3 = time.perf_counter()
    out_boxes: list = [[] for _ in range(q)]
    if n_boxes:
        pts, val = xyz.cpu().numpy(), vals.cpu().numpy()
        for c in range(q):
            kb = candidate_count(int(n_pos[c]))
            out_boxes[c] = boxes_of_points(pts[c, :kb], val[c, :kb], n_boxes)
    t4 = time.perf_counter()
    kk = min(k, m)
    timings = {"index": t1 - t0, "score_select": t2 - t1, "gather": t3 - t2, "boxes": t4 - t3}
    return TopK(rows[:, :kk], vals[:, :kk], xyz[:, :kk], n_pos, out_boxes, m, scored,
                {name: round(v * 1e3, 3) for name, v in timings.items()})


def _sample_scores(g, entry: torch.Tensor, m: int, step: int) -> np.ndarray:
    """The scores [n, Q] float32 of rows 0, step, 2 step, ... (the threshold sample), as ``sparse_weighted_sum``
    computes them (the same bits), by the serial fused kernel with every entry kept: no numba parallel region
    in the caller's thread (it would raise that thread's OpenMP count, hence torch's, to every core, and leave
    OpenMP threads spinning on a machine whose cores the stream needs)."""
    ids = torch.arange(0, m, step)
    q = int(entry.shape[1])
    keep_all = torch.full((q,), -np.inf)
    _, _, vals, _ = kernels.sparse_weighted_sum_select(g.sem_idx, g.sem_w, entry, keep_all, row_ids=ids,
                                                       capacity=len(ids) * q)
    if int(vals.shape[0]) == len(ids) * q:
        return vals.numpy().reshape(len(ids), q)
    return kernels.sparse_weighted_sum(g.sem_idx, g.sem_w, entry, row_ids=ids).numpy()  # a NaN score was left out


def _centres(means: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """``means`` [M, 3] at ``rows`` [Q, k'] -> [Q, k', 3]. On CPU by numpy: torch's parallel index of ~10^5
    rows (a batch of 5000-row answers) pays for OpenMP threads on a busy machine (see ``positive_count``);
    ``np.take`` along axis 0 copies whole rows, ~3x faster than fancy indexing (0.9 vs 2.7 ms for 16 x 5000)."""
    if means.device.type == "cpu" and rows.device.type == "cpu":
        return torch.from_numpy(np.take(means.detach().numpy(), rows.numpy().reshape(-1), axis=0).reshape(*rows.shape, 3))
    return means[rows.reshape(-1).to(means.device)].reshape(*rows.shape, 3)


def _check_embeddings(embeddings) -> torch.Tensor:
    """[Q, D] float32 (a [D] is one query); the dimension is checked against the map by the scoring."""
    if not isinstance(embeddings, torch.Tensor):
        raise SearchError("embeddings", f"got {type(embeddings).__name__}, expected a [Q, D] torch.Tensor")
    e = embeddings.detach()
    if e.ndim == 1:
        e = e[None]
    if e.ndim != 2 or not e.dtype.is_floating_point or not 1 <= e.shape[0] <= MAX_QUERIES or e.shape[1] == 0:
        raise SearchError("embeddings", f"got {tuple(embeddings.shape)} {embeddings.dtype}, expected [Q, D] floating "
                                        f"with 1 <= Q <= {MAX_QUERIES}, D >= 1")
    if not bool(torch.isfinite(e).all()):
        raise SearchError("embeddings", "contain NaN or inf")
    return e.float()


def _is_dense(g, dense: bool | None) -> bool:
    return getattr(g, "features", None) is not None if dense is None else bool(dense)


def _cpu_sparse(g, dense: bool | None = None) -> bool:
    return (not _is_dense(g, dense) and g.sem_idx.device.type == "cpu" and g.codebook is not None
            and g.codebook.ndim == 2 and g.codebook.shape[0] > 0)


def score_and_select(g, emb: torch.Tensor, k: int, *, query: Callable[[torch.Tensor], torch.Tensor] | None = None,
                     workers: int = SCORE_WORKERS, fused: bool | None = None, index: EntryIndex | None = None,
                     codebook: torch.Tensor | None = None, return_scored: bool = False, dense: bool | None = None):
    """Scores of ``emb`` [Q, D] for every Gaussian of ``g`` and the best ``k`` rows per query, ranked.

    Returns (rows [Q, k'] int64, vals [Q, k'] float32, n_pos [Q] int64, M), and the number of rows
    scored when ``return_scored``. ``n_pos`` is as :func:`.select.select_top` defines it. CPU with a
    sparse map and Q >= 2: the fused pass of the module doc (``index``: the map's
    :class:`EntryIndex`; ``codebook``: the map's codebook already in float32, else converted per
    call; ``fused=False`` (None: FUSED_SELECT) scores CHUNK_ROWS blocks and scans each while it is
    in cache). Elsewhere: ``query(emb)`` (or the sparse codebook similarity) + ``select_top``. The
    answer is the same on every path. ``dense``: as :func:`search`.
    """
    k = check_k(k)
    if not (_cpu_sparse(g, dense) and len(emb) >= 2):
        if query is None:
            if _is_dense(g, dense):
                raise SearchError("query", "a dense map's scores need the mapper's query function")
            scores = semantics.codebook_similarity(g.sem_idx, g.sem_w, g.codebook, emb.to(g.sem_idx.device))
            scores = scores if scores.ndim == 2 else scores[:, None]
        else:
            scores = query(emb.to(g.means.device))                  # [M, Q]
        out = (*select_top(scores, k), int(scores.shape[0]))
        return (*out, out[-1]) if return_scored else out
    fused = FUSED_SELECT if fused is None else bool(fused)
    out = _score_and_select_cpu(g, emb, k, max(1, int(workers)), fused, index,
                                g.codebook if codebook is None else codebook)
    return out if return_scored else out[:4]


def _score_and_select_cpu(g, emb: torch.Tensor, k: int, workers: int, fused: bool, index: EntryIndex | None,
                          codebook: torch.Tensor):
    # the per-entry similarities cos(t, C_k) [K, Q], as codebook_similarity computes them (mapper.query)
    entry = semantics.entry_similarity(codebook, emb)
    m, q = int(g.sem_idx.shape[0]), int(emb.shape[0])
    step = sample_step(m)
    sample = None  # the scores of rows 0, step, 2 step, ... [n, Q], evaluated in place (no strided copy)
    if step >= 2:
        sample = _sample_scores(g, entry, m, step)
    thr = thresholds(sample, step, k, q)
    thr_t = torch.from_numpy(thr)                                       # [Q] float32
    row_ids = None  # [R] int64: the only rows scored (None: all)
    if (index is not None and index.num_rows == m and sample is not None and fused
            and bool(np.all(thr > 0))):  # thr > 0: a row without live slots (score 0) is never kept
        cand = index.candidates(entry.numpy(), thr, limit=int(PRUNE_MAX_FRACTION * m))
        if cand is not None:  # score only these rows: the others are below every threshold
            row_ids = torch.from_numpy(cand)
    n_rows = m if row_ids is None else int(row_ids.shape[0])
    # entries kept per column ~ sample_rank * step (all rows without a sample): the output buffer hint
    per_column = m if sample is None else min(m, sample_rank(k, step, len(sample)) * step)
    # fused: 2 ranges per worker (one kernel call each: every call costs GIL round trips, which other
    # threads' Python work can delay), taken next free first; else CHUNK_ROWS blocks (cache-sized)
    workers = max(1, min(workers, n_rows // MIN_ROWS_PER_WORKER))
    size = max(CHUNK_ROWS // 4, -(-n_rows // (2 * workers))) if fused else CHUNK_ROWS
    blocks = list(range(0, n_rows, size))
    starts = iter(enumerate(blocks))
    take = threading.Lock()
    workers = max(1, min(workers, len(blocks)))
    # fused: each block's kept entries, fed to one selector in block order afterwards (rows ascending,
    # so no per-column sort of merged parts); else one selector per worker, merged
    kept: list = [None] * len(blocks)
    parts = [RowSelector(m, k, thr) for _ in range(1 if fused else workers)]
    errors: list[BaseException] = []

    def work(sel: RowSelector) -> None:                                 # blocks of rows, next free first
        prev = numba.get_num_threads()
        numba.set_num_threads(1)                                        # this thread only
        try:
            buf = None if fused else torch.empty((min(CHUNK_ROWS, m), q), dtype=torch.float32)
            while not errors:
                with take:
                    b, r0 = next(starts, (None, None))
                if r0 is None:
                    return
                r1 = min(n_rows, r0 + size)
                if fused:
                    hint = int(1.25 * q * per_column * (r1 - r0) / max(n_rows, 1)) + 1024
                    kept[b] = tuple(t.numpy() for t in kernels.sparse_weighted_sum_select(
                        g.sem_idx, g.sem_w, entry, thr_t, rows=(r0, r1), row_ids=row_ids, capacity=hint))
                    continue
                out = buf[: r1 - r0]
                kernels.sparse_weighted_sum(g.sem_idx[r0:r0 + len(out)], g.sem_w[r0:r0 + len(out)], entry, out=out)
                sel.feed(out.numpy(), r0)
        except BaseException as exc:
            errors.append(exc)
        finally:
            numba.set_num_threads(prev)

    helpers = [threading.Thread(target=work, args=(parts[i % len(parts)],), daemon=True) for i in range(1, workers)]
    for t in helpers:
        t.start()
    work(parts[0])
    for t in helpers:
        t.join()
    if errors:
        raise errors[0]
    if fused:
        for block in kept:
            parts[0].feed_selected(*block)

    def column(c: int) -> np.ndarray:  # a whole column, rarely needed (see RowSelector)
        return kernels.sparse_weighted_sum(g.sem_idx, g.sem_w, entry[:, [c, c]]).numpy()[:, 0]

    # the columns are ranked on the scoring threads, unless there are too few to share
    rows, vals, n_pos = RowSelector.merge(parts).result(column, workers if q >= 4 else 1)
    if sample is not None:  # as select_top defines it (a pruned pass saw only some rows)
        n_pos = positive_count(sample, m)
    return rows, vals, n_pos, m, n_rows
