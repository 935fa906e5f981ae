"""An immutable copy of what a query reads of a session's map, published by the session's writer.

A query of a sparse CPU map reads four arrays: the Gaussians' centres, their cache ids and weights, and
the codebook. Under the session lock a query would wait for the keyframe being fused (and, with the
server's perception, for the perception of that keyframe), and a stream of queries would in turn hold
back the writer. Instead the session copies those arrays once per map revision into a :class:`MapView`
(the writer, right after a keyframe, while the map is still; the codebook is shared, see
:func:`make_view`), and queries search the copy without any
lock: they see the map as of the last finished keyframe, and never wait for the next one.

The view is made only for sessions that are being queried (the first query makes it; a session with no
query for ``IDLE_S`` drops it) and only where the search reads nothing else: a sparse CPU map with
semantics. Elsewhere (dense mode, a GPU map, the full variant's 3D features, a map without semantics)
queries search the live map under the session lock, as before.

Refreshing a view (:class:`ViewKeeper`) copies only what changed: the keeper holds two buffers, the one of
the current view and the one of the view before it. After a keyframe the older buffer, once no query reads
it any more (no :class:`MapView` of it is alive), is brought up to date in place with the rows the keyframe
fused (announced by the engine's ``GaussianStore.track_writes``) and the rows it appended, and becomes the
current view; a full copy is made only for the first view, when the older buffer is still being read, when
it must grow, or when the map changed other than by the worker's frames (a load, a revision the keeper did
not follow). Readers still see an immutable view: a buffer is written only when no view of it exists.
"""

from __future__ import annotations

import threading
import time
import weakref
from dataclasses import dataclass, field

import numpy as np
import torch
from embodiedsplat.gaussians import GaussianStore

IDLE_S = 30.0
"""A session not queried for this long drops its view (memory) and the writer stops refreshing it."""
HEADROOM = 1.25
"""A buffer made by a full copy has room for this many times the map's rows: the keyframes after it
append into it (a full copy again once it is full)."""
MAX_CHANGED_FRACTION = 0.5
"""A refresh that would copy more than this fraction of the rows makes a full copy instead."""


@dataclass(frozen=True)
class MapView:
    """What :func:`embodiedsplat.search.search` reads of a sparse map, copied at one map revision.

    Quacks like the engine's ``GaussianView`` for the search (``means``, ``sem_idx``, ``sem_w``,
    ``codebook``, ``features`` None). Never written after it is made.
    """

    revision: int
    means: torch.Tensor      # [M, 3] float32 Gaussian centres
    sem_idx: torch.Tensor    # [M, S] int32 / int16 codebook ids of the cache slots
    sem_w: torch.Tensor      # [M, S] float32 / float16 / uint8 slot weights (dead slots 0)
    codebook: torch.Tensor   # [K, D] float32 / float16 entries
    created: float = field(default_factory=time.monotonic)   # when this revision was copied
    features = None          # a sparse map: no per-Gaussian features

    buffer: _Buffer | None = None   # the buffer its arrays are rows of (None: a copy of its own)

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes the view holds of its own (the codebook it shares with the map is not counted): its
        buffer's, headroom included, or its own arrays'."""
        if self.buffer is not None:
            return self.buffer.nbytes
        return sum(t.numel() * t.element_size() for t in (self.means, self.sem_idx, self.sem_w))


class _Buffer:
    """Room for the query arrays of ``capacity`` rows; rows ``[0, size)`` are those of the map at ``revision``.
    Written only while no :class:`MapView` of it is alive (``view``, a weak reference, is dead)."""

    def __init__(self, g, capacity: int):
        m = int(g.means.shape[0])
        self.means = torch.empty((capacity, 3), dtype=g.means.dtype)
        self.sem_idx = torch.empty((capacity, *g.sem_idx.shape[1:]), dtype=g.sem_idx.dtype)
        self.sem_w = torch.empty((capacity, *g.sem_w.shape[1:]), dtype=g.sem_w.dtype)
        for mine, live in ((self.means, g.means), (self.sem_idx, g.sem_idx), (self.sem_w, g.sem_w)):
            mine[:m] = live
        self.size, self.revision = m, -1
        self.pending: list[torch.Tensor] | None = []   # rows written in place since ``revision`` (None: all)
        self.view: weakref.ref | None = None

    @property
    def capacity(self) -> int:
        return int(self.means.shape[0])

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.means, self.sem_idx, self.sem_w))

    @property
    def free(self) -> bool:
        """No view of this buffer is alive: it may be written."""
        return self.view is None or self.view() is None

    def fits(self, g) -> bool:
        return (self.capacity >= g.means.shape[0] and self.sem_idx.dtype == g.sem_idx.dtype
                and self.sem_w.dtype == g.sem_w.dtype and self.sem_idx.shape[1:] == g.sem_idx.shape[1:]
                and self.means.dtype == g.means.dtype)

    def refresh(self, g) -> int | None:
        """Bring rows ``[0, M)`` up to ``g`` (the live map): the pending rows and the appended ones.
        Returns the rows copied, or None (nothing written) when a full copy is the better deal."""
        m = int(g.means.shape[0])
        if self.pending is None or m < self.size:
            return None
        mark = np.zeros(self.size, np.bool_)     # the changed rows, once each and ascending (no sort)
        for r in self.pending:
            r = r.numpy()
            mark[r[r < self.size]] = True
        rows = torch.from_numpy(np.flatnonzero(mark).astype(np.int64, copy=False))
        if int(rows.numel()) + (m - self.size) > MAX_CHANGED_FRACTION * m:
            return None
        for mine, live in ((self.means, g.means), (self.sem_idx, g.sem_idx), (self.sem_w, g.sem_w)):
            if rows.numel():
                mine.index_copy_(0, rows, live.index_select(0, rows))
            mine[self.size:m] = live[self.size:m]
        copied = int(rows.numel()) + m - self.size
        self.size, self.pending = m, []
        return copied

    def publish(self, revision: int, codebook: torch.Tensor) -> MapView:
        self.revision = revision
        view = MapView(revision, self.means[:self.size], self.sem_idx[:self.size], self.sem_w[:self.size], codebook,
                       buffer=self)
        self.view = weakref.ref(view)
        return view


class ViewKeeper:
    """The query views of one session: the current one and the buffer of the one before (module doc).

    Called by the session's writer (:meth:`refresh`, after a frame that changed the map) and by readers that
    found no view (:meth:`full`), both under the session lock; :attr:`view` is read without it.
    """

    def __init__(self) -> None:
        self.view: MapView | None = None
        self._spare: _Buffer | None = None
        self._trackers: list = []
        self._lock = threading.Lock()      # refresh / full / drop, in case a caller holds no session lock
        self.stats = {"full": 0, "incremental": 0, "rows_copied": 0}

    @property
    def nbytes(self) -> int:
        """Bytes held: the current view's buffer and the spare (headroom included)."""
        view, spare = self.view, self._spare
        out = 0 if view is None else view.nbytes
        if spare is not None and (view is None or spare is not view.buffer):
            out += spare.nbytes
        return out

    def drop(self) -> None:
        """Forget every view and buffer (memory; the trackers stop collecting)."""
        with self._lock:
            self.view, self._spare = None, None
            self._close_trackers()

    def _close_trackers(self) -> None:
        for t in self._trackers:
            t.close()
        self._trackers = []

    def _track(self, mapper) -> None:
        """Watch the in-place writes of the stores the query arrays live in (geometry and semantic caches)."""
        self._close_trackers()
        stores = [getattr(mapper, "store", None)] + [getattr(f, "caches", None) for f in getattr(mapper, "fields", [])]
        self._trackers = [s.track_writes() for s in stores if isinstance(s, GaussianStore)]

    def full(self, mapper) -> MapView:
        """A full copy of ``mapper``'s query arrays (the map is still: the caller holds the session lock)."""
        with self._lock:
            return self._full(mapper)

    def _full(self, mapper, chained: bool = False) -> MapView:
        """``chained``: the old view's buffer knows the rows changed since its revision (its ``pending``)."""
        g = mapper.gaussians()
        if not chained:
            self._track(mapper)                  # from here on every in-place write is seen
        old = self.view
        m = int(g.means.shape[0])
        buf = _Buffer(g, max(m, int(HEADROOM * m)))
        # the buffer of the old view becomes the spare (refreshed in place next time, once nobody reads it)
        self._spare = old.buffer if old is not None and old.buffer is not None else None
        if self._spare is not None and not chained:
            self._spare.pending = None           # behind by changes nobody followed: a full copy when reused
        self.view = buf.publish(int(mapper.revision), g.codebook)
        self.stats["full"] += 1
        return self.view

    def refresh(self, mapper, revision_before: int) -> MapView:
        """After a frame of the writer changed the map from ``revision_before`` to ``mapper.revision``: the view
        of the map now, refreshed in place in the spare buffer where it can be (module doc)."""
        with self._lock:
            old = self.view
            chained = (old is not None and old.buffer is not None and old.revision == revision_before
                       and int(mapper.revision) == revision_before + 1 and self._trackers)
            if not chained:
                return self._full(mapper)
            rows = [t.take() for t in self._trackers]
            changed = None if any(r is None for r in rows) else torch.cat(rows)
            cur, spare = old.buffer, self._spare
            for b in (cur, spare):              # both are behind the map by this frame's writes
                if b is not None and b.pending is not None:
                    b.pending = None if changed is None else b.pending + [changed]
            g = mapper.gaussians()
            copied = None
            if spare is not None and spare.free and spare.fits(g):
                copied = spare.refresh(g)
            if copied is None:                   # still read, too small, or too much changed
                return self._full(mapper, chained=True)
            self._spare = cur
            self.view = spare.publish(int(mapper.revision), g.codebook)
            self.stats["incremental"] += 1
            self.stats["rows_copied"] += copied
            return self.view


def viewable(mapper) -> bool:
    """Whether queries of ``mapper`` can search a :class:`MapView` (a sparse CPU map with semantics)."""
    config = getattr(mapper, "config", None)
    if config is None or getattr(config, "semantic_mode", "sparse") == "dense" or not hasattr(mapper, "gaussians"):
        return False
    if getattr(mapper, "feature_dim", None) is None or len(mapper) == 0:
        return False
    return torch.device(getattr(config, "device", "cpu")).type == "cpu"


def make_view(mapper) -> MapView:
    """Copy the query arrays of ``mapper`` (the caller holds the map still: the session lock).

    The codebook is not copied: ``g.codebook`` is the first K rows of the engine's codebook, whose rows are
    written once when appended and never again (growth moves them to a new tensor, a load replaces it), so
    the K rows this view names stay as they are (tests/service/test_query_view.py checks it).
    """
    g = mapper.gaussians()
    return MapView(int(mapper.revision), g.means.clone(), g.sem_idx.clone(), g.sem_w.clone(), g.codebook)
