"""Micro-batching of the concurrent queries of one session: one search for all of them.

The search (``OnlineMapper.top_k``, :mod:`embodiedsplat.search`) is memory-bound: scoring Q
embeddings at once costs little more than scoring one. A :class:`QueryBatcher` keeps a queue per
session. The first request to arrive while no batch runs leads: it takes every queued request (up
to ``max_columns`` query vectors), runs one ``top_k`` for all of them with the largest ``k`` under
the session lock, then wakes the others. Requests arriving meanwhile queue for the next batch,
whose leader is the oldest of them, so every request thread runs at most one batch: its own.

A sparse CPU map is searched in the session's query view (:mod:`.query_view`: a copy of the map as of
its last keyframe), without the session lock: a batch never waits for a keyframe being fused, and the
writer never waits for a batch. Elsewhere the batch searches the live map under the session lock.

A batch of a session whose ingest queue holds more than ``yield_depth`` frames (a stream that fell behind)
yields to the stream: it scores on ``workers_ingesting`` threads (the server's default: 1 of the engine's 2),
so that the other core stays with the worker (the answers are the same bits), and it first waits up to
``yield_ms`` (the server's default: 0, no wait) for the worker to catch up: a live stream must keep up with its camera, and a closed loop of
many query clients would otherwise take every cycle a busy machine has. The entry index is allowed only
once the view's map revision is ``index_after_s`` old, and not while more than ``yield_depth`` frames are
queued: a map that changes every few hundred milliseconds (a live stream), or is about to (a stream
that fell behind), would rebuild it at every keyframe for a few searches.

A leader may wait a little for the requests it expects (``fill_ms``, off at 0): scoring costs about as
much for 2 columns as for 16 (a fixed cost per row), so in a closed loop of clients the batches would
alternate big / small (a request arriving while a batch runs leads the next one with the one or two others
that missed it, while the big batch's clients are still reading their answers). The demand is the number of
requests of the last finished batch: until as many requests have arrived since it finished (or the queue
holds ``max_columns`` columns), the leader waits, but never past ``fill_ms`` after that batch finished, or
that batch's scoring time if longer (a loaded machine spreads the clients' returns as it slows the scoring,
and a request that misses the batch waits about that long for the next one anyway). A
lone client (a batch of one, then its next request) never waits, nor does the first request after an idle
spell (its window closed), nor any request while a batch runs (it queues as before). A wait that ends
short (a client left) lowers the demand to the batch it formed.

A vector that several requests of a batch share (bit for bit: the same prompt's cached embedding) is
scored once, as one column, and its answer goes to each of them.

Answers do not depend on the batch (the engine's ranking is a total order, and a lone query is
scored as two identical columns), and a batch that fails is retried request by request so that an
error reaches only the request that caused it. This module holds no scoring code: queueing, the
leader and its wake-ups only.
"""

from __future__ import annotations

import threading
import time
import weakref
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import torch

from embodiedsplat.search.topk import SCORE_WORKERS


@dataclass
class QueryJob:
    """One request: ``emb`` [q, D] float32 unit vectors, ``k`` ranked rows needed per vector."""

    emb: torch.Tensor
    k: int
    features: str = "2d"                # "2d" | "3d" | "ensemble" (full-variant maps); batched only with its kind
    rows: np.ndarray | None = None      # [q, k'] int64 Gaussian indices, ranked (k' = min(k, M))
    vals: np.ndarray | None = None      # [q, k'] float32 scores
    xyz: np.ndarray | None = None       # [q, k', 3] float32 centres
    n_pos: np.ndarray | None = None     # [q] int64 positively scoring Gaussians
    num_gaussians: int = 0
    revision: int | None = None         # the query view's map revision searched (None: the live map, under the lock)
    timings_ms: dict = field(default_factory=dict)
    error: BaseException | None = None
    done: bool = False
    _t_submit: float = field(default_factory=time.perf_counter)
    _wake: threading.Event = field(default_factory=threading.Event)


class QueryBatcher:
    """Per-session batcher. ``session`` needs ``.lock`` and ``.mapper`` (``top_k``, ``search_cache_bytes``).

    Holds the session by a weak reference: a batcher kept in a ``WeakKeyDictionary`` keyed by its
    session (as the REST layer does) must not keep that session, nor its map, alive.
    """

    def __init__(self, session, max_columns: int = 32, use_index: bool = True, index_after_s: float = 0.0,
                 yield_ms: float = 0.0, yield_depth: int = 8, workers_ingesting: int | None = None,
                 fill_ms: float = 0.0):
        from embodiedsplat.search import SearchCache

        self._session = weakref.ref(session)
        self.max_columns = max_columns
        self.use_index = bool(use_index)
        self.index_after_s = float(index_after_s)
        self.yield_s, self.yield_depth = float(yield_ms) / 1e3, int(yield_depth)
        if workers_ingesting is not None and (isinstance(workers_ingesting, bool) or int(workers_ingesting) < 1):
            raise ValueError(f"workers_ingesting: got {workers_ingesting!r}, expected a positive int or None")
        self.workers_ingesting = None if workers_ingesting is None else int(workers_ingesting)
        if isinstance(fill_ms, bool) or not 0 <= float(fill_ms) < float("inf"):
            raise ValueError(f"fill_ms: got {fill_ms!r}, expected a finite number >= 0")
        self.fill_s = float(fill_ms) / 1e3
        self._cache = SearchCache()   # derived data of the session's query views (one leader at a time)
        self.gate = threading.Lock()  # held by a leader while it scores (a test holds it to queue a batch)
        self._mutex = threading.Lock()
        self._queue: deque[QueryJob] = deque()
        self._queued_columns = 0   # query vectors in the queue
        self._busy = False  # a leader is running (invariant: queued jobs => busy)
        self._arrived = threading.Condition(self._mutex)   # a leader filling its batch waits on it
        self._demand = 0           # requests of the last finished batch (expected back in a closed loop)
        self._since = 0            # requests submitted since that batch finished
        self._finished_at = 0.0    # perf_counter of that batch's end; its fill window closes _window_s later
        self._window_s = 0.0       # max(fill_s, that batch's scoring time)
        self.filling = 0           # leaders now waiting for their batch to fill (0 or 1; tests watch it)

    @property
    def session(self):
        s = self._session()
        if s is None:
            raise LookupError("the batcher's session is gone")
        return s

    def run(self, emb: torch.Tensor, k: int, features: str = "2d") -> QueryJob:
        """Score ``emb`` [q, D] with whatever else is pending; returns the filled job (check ``.error``)."""
        job = QueryJob(emb, int(k), features)
        columns = len(emb)
        with self._mutex:
            self._queue.append(job)
            self._queued_columns += columns
            self._since += 1
            lead = not self._busy
            self._busy = True
            if self.filling:
                self._arrived.notify()
        if not lead:
            job._wake.wait()
            if job.done:
                return job
        batch: list[QueryJob] = []
        scored_s = None   # the batch's scoring time (None: it did not finish)
        try:  # this thread leads; its job is at the head of the queue
            with self._mutex:
                filled = self._fill()
                columns = 0
                while self._queue and (not batch or (columns + len(self._queue[0].emb) <= self.max_columns
                                                     and self._queue[0].features == batch[0].features)):
                    batch.append(self._queue.popleft())
                    self._queued_columns -= len(batch[-1].emb)
                    columns += len(batch[-1].emb)
            with self.gate:
                t1 = time.perf_counter()
                self._score(batch)
                scored_s = time.perf_counter() - t1
            for j in batch:
                j.timings_ms["batch_fill"] = round(filled * 1e3, 3)
        finally:
            with self._mutex:
                self._demand, self._since, self._finished_at = len(batch), 0, time.perf_counter()
                self._window_s = max(self.fill_s, scored_s) if scored_s is not None and self.fill_s > 0 else self.fill_s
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

    def _fill(self) -> float:
        """Called by a leader with ``_mutex`` held: wait (releasing it) while fewer requests arrived since the last
        batch finished than that batch held, the queue holds fewer than ``max_columns`` columns and the fill window
        (``_window_s`` after that batch's end) is open. Returns the seconds waited."""
        if self.fill_s <= 0:
            return 0.0
        t0 = time.perf_counter()
        deadline, waited = self._finished_at + self._window_s, False
        while self._since < self._demand and self._queued_columns < self.max_columns:
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            waited = True
            self.filling += 1
            try:
                self._arrived.wait(left)
            finally:
                self.filling -= 1
        return time.perf_counter() - t0 if waited else 0.0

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

    def score_workers(self, session) -> int:
        """Scoring threads of a batch on the query view: ``workers_ingesting`` while more than ``yield_depth``
        frames are queued for the session's worker (a stream that fell behind: the cores the batch does not
        take stay with it), else the engine's default."""
        if self.workers_ingesting is not None and getattr(session, "frames_queued", 0) > self.yield_depth:
            return min(self.workers_ingesting, SCORE_WORKERS)
        return SCORE_WORKERS

    def cache_bytes(self) -> int:
        """Memory of the search data of the session: its query view and the entry index / codebook copy
        derived from it or from the live map (0 for a session that is gone)."""
        s = self._session()
        if s is None:
            return 0
        return int(s.mapper.search_cache_bytes()) + int(getattr(s, "view_bytes", 0)) + int(self._cache.nbytes)

    def _score_together(self, batch: list[QueryJob]) -> None:
        t0 = time.perf_counter()
        emb, inverse = _unique_rows(torch.cat([j.emb for j in batch]))   # [U, D] distinct vectors, [Q] -> U
        k = max(j.k for j in batch)
        session = self.session
        waited = 0.0
        if self.yield_s > 0 and hasattr(session, "wait_ingest"):   # a stream that fell behind goes first
            waited = session.wait_ingest(self.yield_depth, self.yield_s)
        view = session.query_view() if batch[0].features == "2d" and hasattr(session, "query_view") else None
        if view is not None:   # the map as of its last keyframe, no lock (see the module doc)
            from embodiedsplat.search import search

            t1 = time.perf_counter()
            # the entry index only for a map that stays: one that is still (index_after_s) and has no frames
            # queued behind a stream that fell behind (their keyframes would make it a new map: the p99 of
            # the realistic benchmark row was the batch that built an index of 1.4M Gaussians, ~0.7 s)
            index = (self.use_index and time.monotonic() - view.created >= self.index_after_s
                     and getattr(session, "frames_queued", 0) <= self.yield_depth)
            workers = self.score_workers(session)
            res = search(view, emb, k, revision=view.revision, cache=self._cache, use_index=index, dense=False,
                         workers=workers)
            revision = view.revision
        else:
            revision, workers = None, SCORE_WORKERS
            with session.lock:  # only what needs a consistent map
                t1 = time.perf_counter()
                feats = {} if batch[0].features == "2d" else {"features": batch[0].features}
                res = session.mapper.top_k(emb, k, use_index=self.use_index, **feats)  # ranked [Q, k'] rows and centres
        t2 = time.perf_counter()
        rows, vals, n_pos, xyz = (t.cpu().numpy() for t in (res.rows, res.scores, res.n_pos, res.xyz))
        if inverse is not None:   # the answers of the repeated vectors (the same text asked by several requests)
            rows, vals, n_pos, xyz = rows[inverse], vals[inverse], n_pos[inverse], xyz[inverse]
        t3 = time.perf_counter()
        engine = res.timings_ms
        timings = {"ingest_yield": round(waited * 1e3, 3), "lock_wait": round((t1 - t0 - waited) * 1e3, 3), "index": engine["index"],
                   "score_select": engine["score_select"],
                   "gather": round(engine["gather"] + (t3 - t2) * 1e3, 3),
                   "rows_scored": res.rows_scored, "batch_columns_scored": int(emb.shape[0]), "score_workers": workers}
        m = res.num_gaussians
        c = 0
        for j in batch:
            q = len(j.emb)
            kk = min(j.k, m)
            j.rows, j.vals, j.xyz, j.n_pos = rows[c:c + q, :kk], vals[c:c + q, :kk], xyz[c:c + q, :kk], n_pos[c:c + q]
            j.num_gaussians, j.revision = m, revision
            j.timings_ms = {"batch_wait": round((t0 - j._t_submit) * 1e3, 3), **timings,
                            "batch_queries": sum(len(b.emb) for b in batch)}
            j.done = True
            c += q


def _unique_rows(emb: torch.Tensor) -> tuple[torch.Tensor, np.ndarray | None]:
    """``emb`` [Q, D] float32 -> (its distinct rows [U, D] in first-seen order, [Q] int64 index of each row's copy
    among them; None when all Q are distinct). Bit-equal rows only: a repeated prompt's cached embedding, a
    client sending the same vector twice; the scores of a column do not depend on the other columns."""
    seen: dict[bytes, int] = {}
    inverse = np.empty(len(emb), np.int64)
    keep: list[int] = []
    for i, row in enumerate(emb.contiguous().numpy()):
        j = seen.setdefault(row.tobytes(), len(keep))
        if j == len(keep):
            keep.append(i)
        inverse[i] = j
    if len(keep) == len(emb):
        return emb, None
    return emb[keep], inverse
