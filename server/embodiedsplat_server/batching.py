"""Micro-batching of the concurrent queries of one session: one scoring pass for all of them.

The codebook score (``mapper.query``) is memory-bound: scoring Q embeddings at once costs little
more than scoring one. A :class:`QueryBatcher` keeps a queue per session. The first request to
arrive while no batch runs leads: it takes every queued request (up to ``max_columns`` query
vectors), scores them in one pass (:func:`score_and_select`: on CPU the engine's fused
score-and-threshold kernel over the rows that can reach a threshold, found with the map's
:class:`EntryIndex`; elsewhere ``mapper.query([Q, D])``), selects the rows each one needs and
gathers their centres, all under the session lock, then wakes the others. Requests arriving meanwhile queue for the next batch, whose leader is the oldest of them,
so every request thread scores at most one batch: its own.

Answers do not depend on the batch: the ranking is a total order (score, then index), a single
query is scored as two identical columns (the engine's one-column kernel rounds differently from
its multi-column one), and a batch that fails is retried request by request so an error reaches
only the request that caused it.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numba
import numpy as np
import torch

from embodiedsplat import kernels, semantics

from .entry_index import EntryIndex
from .regions import RowSelector, positive_count, sample_rank, sample_step, select_top, thresholds

CHUNK_ROWS = 1 << 15
"""Rows scored per kernel call on CPU: the [CHUNK_ROWS, Q] score block stays in cache for the scan."""
SCORE_WORKERS = 2
"""Threads that score a batch's row blocks (the leader and helpers, each taking the next block as
it is done, with one numba thread each, so a busy core only slows its own share; 1 = the leader
alone). In a burst the other requests of the batch wait for it, so the cores are otherwise idle."""
MIN_ROWS_PER_WORKER = 1 << 14
"""A helper thread only for at least this many rows to score each: below, starting and joining it
costs more than it saves (a lone query on a pruned map scores ~10k rows). Not much higher: a batch
on one thread is more exposed to a core taken by other work."""
FUSED_SELECT = True
"""Score and threshold in one pass (``kernels.sparse_weighted_sum_select``: no [CHUNK_ROWS, Q] block
is written and scanned again); False = ``sparse_weighted_sum`` into a block, then ``RowSelector.feed``."""
PRUNE_MAX_FRACTION = 0.5
"""With an :class:`EntryIndex`, only the rows holding a hot entry are scored, unless they are more
than this fraction of the map (then a full pass is as cheap)."""
INDEX_EVIDENCE = 8
"""Batches the index serves (over one or more map revisions) before its usefulness is judged: if none
of them pruned, it is dropped and none is built for the next INDEX_PAUSE map revisions (its memory,
build and candidate check would cost for nothing), then it is tried again."""
INDEX_PAUSE = 16


@dataclass
class QueryJob:
    """One request: ``emb`` [q, D] float32 unit vectors, ``k`` ranked rows needed per vector."""

    emb: torch.Tensor
    k: int
    rows: np.ndarray | None = None      # [q, k'] int64 Gaussian indices, ranked (k' = min(k, M))
    vals: np.ndarray | None = None      # [q, k'] float32 scores
    xyz: np.ndarray | None = None       # [q, k', 3] float32 centres
    n_pos: np.ndarray | None = None     # [q] int64 positively scoring Gaussians
    num_gaussians: int = 0
    timings_ms: dict = field(default_factory=dict)
    error: BaseException | None = None
    done: bool = False
    _t_submit: float = field(default_factory=time.perf_counter)
    _wake: threading.Event = field(default_factory=threading.Event)


class PreparedMap(NamedTuple):
    """What the batcher derives once per map revision (under the session lock)."""

    key: tuple                   # (revision, M, K) of the map it was derived from
    index: EntryIndex | None     # built at the revision's 2nd batch (None before, or when not wanted)
    codebook: torch.Tensor       # [K, D] float32 (the map's own tensor when it is float32 already)
    copied: bool                 # codebook is a converted copy (counts in cache_bytes)


class QueryBatcher:
    """Per-session batcher. ``session`` needs ``.lock`` and ``.mapper`` (``gaussians()``, ``query()``)."""

    def __init__(self, session, max_columns: int = 32, use_index: bool = True):
        self.session = session
        self.max_columns = max_columns
        self.use_index = bool(use_index)
        self._mutex = threading.Lock()
        self._queue: deque[QueryJob] = deque()
        self._busy = False  # a leader is running (invariant: queued jobs => busy)
        self._prepared: PreparedMap | None = None
        self._index_uses = self._index_prunes = 0   # batches the current index served / pruned
        self._index_pause = 0                       # map revisions left without an index
        self._index_wanted = False                  # build one at the next batch on the same revision

    def run(self, emb: torch.Tensor, k: int) -> QueryJob:
        """Score ``emb`` [q, D] with whatever else is pending; returns the filled job (check ``.error``)."""
        job = QueryJob(emb, int(k))
        with self._mutex:
            self._queue.append(job)
            lead = not self._busy
            self._busy = True
        if not lead:
            job._wake.wait()
            if job.done:
                return job
        batch: list[QueryJob] = []
        try:  # this thread leads; its job is at the head of the queue
            with self._mutex:
                columns = 0
                while self._queue and (not batch or columns + len(self._queue[0].emb) <= self.max_columns):
                    batch.append(self._queue.popleft())
                    columns += len(batch[-1].emb)
            self._score(batch)
        finally:
            with self._mutex:
                if self._queue:
                    self._queue[0]._wake.set()  # the oldest waiting job leads the next batch
                else:
                    self._busy = False
            for j in batch:
                if not j.done:
                    j.error = j.error or RuntimeError("query batch aborted")
                    j.done = True
                if j is not job:
                    j._wake.set()
        return job

    def _score(self, batch: list[QueryJob]) -> None:
        try:
            self._score_together(batch)
        except Exception as exc:
            if len(batch) == 1:
                batch[0].error = exc
                batch[0].done = True
                return
            for j in batch:  # find whose request it was
                try:
                    self._score_together([j])
                except Exception as e:
                    j.error = e
                    j.done = True

    def cache_bytes(self) -> int:
        """Memory of the derived query data held for the map: the entry index and the float32 codebook
        copy (0 when the codebook is float32 already: no copy is made)."""
        p = self._prepared
        if p is None:
            return 0
        out = 0 if p.index is None else int(p.index.rows.nbytes + p.index.offsets.nbytes)
        return out + (p.codebook.numel() * p.codebook.element_size() if p.copied else 0)

    def _prepare(self, g) -> tuple[EntryIndex | None, torch.Tensor | None]:
        """The inverted entry index (when ``use_index``) and the float32 codebook of the current map;
        (None, None) where they do not apply (dense mode, not on CPU, no codebook, a mapper without
        ``revision``). The codebook copy is made at the first batch of a map revision, the index at
        its second: a map that changes between every batch (fast ingest) never pays for an index."""
        revision = getattr(self.session.mapper, "revision", None)
        if revision is None or not _cpu_sparse(g):
            return None, None
        key = (revision, int(g.sem_idx.shape[0]), int(g.codebook.shape[0]))
        if self._prepared is None or self._prepared.key != key:
            self._index_wanted = self.use_index and self._index_pause == 0
            self._index_pause = max(0, self._index_pause - 1)
            codebook = g.codebook.float().contiguous()
            self._prepared = PreparedMap(key, None, codebook, codebook.data_ptr() != g.codebook.data_ptr())
        elif self._index_wanted:  # the same map as the last batch: worth an index now
            self._index_wanted = False
            self._prepared = self._prepared._replace(index=EntryIndex.build(g.sem_idx, g.sem_w, key[2]))
        return self._prepared.index, self._prepared.codebook

    def _judge_index(self, pruned: bool) -> None:
        """Count a batch the index served; after INDEX_EVIDENCE of them (over one or more revisions)
        with none pruned, drop it (its memory too) and build none for INDEX_PAUSE map revisions."""
        self._index_uses += 1
        self._index_prunes += pruned
        if self._index_uses < INDEX_EVIDENCE:
            return
        if self._index_prunes == 0:          # this map's queries cover it: the index costs for nothing
            self._index_pause = INDEX_PAUSE
            self._prepared = self._prepared._replace(index=None)
        self._index_uses = self._index_prunes = 0

    def _score_together(self, batch: list[QueryJob]) -> None:
        t0 = time.perf_counter()
        emb = torch.cat([j.emb for j in batch])                       # [Q, D]
        if len(emb) == 1:
            emb = emb.expand(2, -1)                                   # the multi-column kernel, as in batches
        k = max(j.k for j in batch)
        with self.session.lock:  # only what needs a consistent map
            t1 = time.perf_counter()
            g = self.session.mapper.gaussians()
            index, codebook = self._prepare(g)
            t_index = time.perf_counter()
            rows, vals, n_pos, m, scored = score_and_select(self.session.mapper, g, emb, k, index=index,
                                                            codebook=codebook, return_scored=True)  # [Q, k'] ranked
            t2 = time.perf_counter()
            if index is not None:
                self._judge_index(scored < m)
            xyz = g.means[rows.reshape(-1).to(g.means.device)].reshape(*rows.shape, 3)
        rows, vals, n_pos, xyz = rows.cpu().numpy(), vals.cpu().numpy(), n_pos.cpu().numpy(), xyz.cpu().numpy()
        t3 = time.perf_counter()
        timings = {"lock_wait": t1 - t0, "index": t_index - t1, "score_select": t2 - t_index, "gather": t3 - t2}
        timings = {name: round(v * 1e3, 3) for name, v in timings.items()} | {"rows_scored": scored}
        c = 0
        for j in batch:
            q = len(j.emb)
            kk = min(j.k, m)
            j.rows, j.vals, j.xyz, j.n_pos = rows[c:c + q, :kk], vals[c:c + q, :kk], xyz[c:c + q, :kk], n_pos[c:c + q]
            j.num_gaussians = m
            j.timings_ms = {"batch_wait": round((t0 - j._t_submit) * 1e3, 3), **timings,
                            "batch_queries": sum(len(b.emb) for b in batch)}
            j.done = True
            c += q


def _cpu_sparse(g) -> bool:
    return (g.features is None and g.sem_idx.device.type == "cpu" and g.codebook is not None
            and g.codebook.ndim == 2 and g.codebook.shape[0] > 0)


def score_and_select(mapper, g, emb: torch.Tensor, k: int, workers: int = SCORE_WORKERS,
                     fused: bool | None = None, index: EntryIndex | None = None,
                     codebook: torch.Tensor | None = None, return_scored: bool = False):
    """Scores of ``emb`` [Q, D] for every Gaussian and the best ``k`` rows per query, ranked.

    Returns (rows [Q, k'] int64, vals [Q, k'] float32, n_pos [Q] int64, M), and the number of rows
    scored when ``return_scored``. ``n_pos`` is as :func:`regions.select_top` defines it. On CPU with
    a sparse map the [M, Q] scores are never materialised: per-query thresholds come from a strided
    row sample, then the engine's fused kernel (the sum ``mapper.query`` uses, so the same bits)
    keeps the entries at or above them, 2 row ranges per thread on ``workers`` threads; with
    ``index`` (the map's :class:`EntryIndex`) only the rows that can reach a threshold are scored;
    ``codebook``: the map's codebook already in float32 (else converted per call). ``fused=False``
    (None: FUSED_SELECT) scores CHUNK_ROWS blocks and scans each while it is in cache. Elsewhere
    (dense mode, GPU, empty codebook): ``mapper.query`` + ``select_top``. The answer is the same on
    every path.
    """
    if not (_cpu_sparse(g) and len(emb) >= 2):
        scores = mapper.query(emb.to(g.means.device))                  # [M, Q]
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
        sample = kernels.sparse_weighted_sum(g.sem_idx, g.sem_w, entry, row_ids=torch.arange(0, m, step)).numpy()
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
