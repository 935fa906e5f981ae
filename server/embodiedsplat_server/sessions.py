"""Sessions: one map, one bounded queue and one worker thread (the map's only writer) per session.

The asyncio side (gRPC handlers) acquires a queue slot *before* reading the next frame from the
wire, so a full queue stalls the sender through HTTP/2 flow control; the worker releases the slot
when the frame is done. Readers (REST) take the session lock and see the map between two frames.

This is the session domain: it speaks engine frames and plain results, no protobuf. The gRPC layer
(``grpc_service``, with ``codec`` as its wire decoder) hands :meth:`Session.accept` a sequence number
and a frame (or the decoder that makes it, run in the decode pool) and turns the
:class:`FrameResult` it gets back into a ``FrameAck``.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures as cf
import enum
import functools
import hashlib
import inspect
import json
import logging
import math
import os
import queue
import re
import secrets
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from embodiedsplat.errors import EmbeddingSpaceError, FrameError
from embodiedsplat.frame import Frame
from embodiedsplat.gaussians import DeferredRows, release_deferred
from embodiedsplat.io.snapshot import save_snapshot

from . import faults
from .errors import FrameTooLarge, ServiceError
from .framelog import FrameLog, LogWriteError, UnprovenLog
from .mappers import Mapper, MapperFactory, SkipsByPose
from .query_view import IDLE_S, MapView, ViewKeeper, viewable
from .quotas import KeyRateLimiter, QuotaExceeded
from .settings import Settings
from .text_cache import TextEmbeddingCache
from .threads import TorchThreads
from .validation import SESSION_MAP_CONFIG, check_map_config

log = logging.getLogger("embodiedsplat.server")
_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")   # always fullmatch: "$" would accept a trailing newline
SNAPSHOT_NAME = re.compile(r"snap-(\d{20})\.snap")   # snap-<applied seq + 1>.snap
SESSION_FILE = "session.json"
LOG_DIR = "log"
_STOP = object()


class MemoryCapReached(ServiceError):
    """The session's map is over ``--session-memory-mb``: new frames are refused (RESOURCE_EXHAUSTED)."""

    def __init__(self, session: Session):
        cap_mb = session.manager.settings.session_memory_mb
        super().__init__(
            "RESOURCE_EXHAUSTED", 507,
            f"session {session.id!r} reached its memory cap: the map holds {session.resident_bytes} bytes "
            f"({session.memory_bytes} of live rows) and its query view {session.view_bytes} "
            f"({session.held_bytes / 2**20:.2f} MiB), the cap is {cap_mb:g} MiB "
            "(--session-memory-mb); "
            "frames are refused, queries, render, export and snapshot still work", "session_memory_mb",
        )


def not_found(sid: str) -> ServiceError:
    return ServiceError("NOT_FOUND", 404, f"session {sid!r} does not exist")


def key_owner(api_key: str | None) -> str:
    """A stable, non-reversible id of the key that owns a session ("" when auth is off)."""
    return hashlib.sha256(api_key.encode()).hexdigest()[:16] if api_key else ""


class FrameStatus(enum.Enum):
    """What became of one frame (the wire's ``FrameAck.Status`` names are these with a ``STATUS_`` prefix)."""

    APPLIED = 1     # a keyframe: fused into the map
    SKIPPED = 2     # not a keyframe: the map did not change
    REJECTED = 3    # refused: ``FrameResult.code`` / ``field`` / ``error`` say why


@dataclass
class FrameResult:
    """The answer to one accepted frame, given to the ``done`` callback of :meth:`Session.accept`."""

    seq: int
    status: FrameStatus = FrameStatus.SKIPPED
    code: str = ""              # a gRPC status code name when REJECTED: INVALID_ARGUMENT, RESOURCE_EXHAUSTED, INTERNAL
    field: str = ""             # the offending field when REJECTED
    error: str = ""
    keyframe: bool = False
    queue_depth: int = 0        # frames of the session still queued after this one
    num_gaussians: int = 0
    codebook_size: int = 0
    frames_processed: int = 0
    processing_ms: float = 0.0
    queue_wait_ms: float = 0.0
    durable: bool = False       # the frame's log record is on disk under --fsync always / batch
    reference_only: bool = False  # a stereo keyframe kept as a reference only (no Gaussians yet)
    note: str = ""              # why a keyframe added nothing

    def reject(self, code: str, field: str, error: str) -> None:
        self.status, self.code, self.field, self.error = FrameStatus.REJECTED, code, field, error


FrameSource = Frame | Callable[[], Frame]
"""A frame, or a decoder that makes one (run in the decode pool; raises FrameError for a bad frame)."""


def namespaced(owner: str, sid: str) -> str:
    """Where a session lives: ids are per key, so one key's ids tell nothing about another's (the same id
    may exist under two keys). Also the stem of its snapshot file ("." is never in an id)."""
    return f"{owner}.{sid}" if owner else sid


_OWNER = re.compile(r"[0-9a-f]{16}")


def split_key(key: str) -> tuple[str, str]:
    """(owner, session id) of a :func:`namespaced` key or session folder name; ValueError if it is neither."""
    owner, _, sid = key.rpartition(".")
    if (owner and not _OWNER.fullmatch(owner)) or not _ID.fullmatch(sid):
        raise ValueError(f"{key!r} is not a session key ([<16 hex>.]<id matching [A-Za-z0-9_-]{{1,64}}>)")
    return owner, sid


@dataclass
class Work:
    seq: int
    decoded: cf.Future | None               # -> embodiedsplat.Frame (or raises FrameError); None: not started
    enqueued: float
    done: Callable[[FrameResult], None]     # thread-safe
    record: bytes | None = None             # the frame's bytes as received: what the frame log stores
    released: Callable[[], None] | None = None   # the worker is done with it (its ack may still wait)
    pose: torch.Tensor | None = None        # [4, 4] float64 validated pose from the header (None: unknown)
    decoder: Callable[[], Frame] | None = None   # makes the frame when ``decoded`` is None
    predicted: bool | None = None           # the keyframe guess at accept time (None: none made)
    header: Callable[[], bytes] | None = None   # the record to log instead when the keyframe test skips it

    def frame(self) -> Frame:
        """The decoded frame: the decode pool's result, or decoded here (a guessed skip that is a keyframe)."""
        return self.decoded.result() if self.decoded is not None else self.decoder()


@dataclass
class Counters:
    frames_received: int = 0
    frames_processed: int = 0
    frames_rejected: int = 0
    keyframes: int = 0
    last_seq: int = -1          # the last frame applied (or refused for good) and durable: the resume point
    last_error: str = ""

    @classmethod
    def from_dict(cls, d: dict) -> Counters:
        """Counters read from disk, validated (StateError-free: ValueError on a bad field)."""
        c = cls()
        for name in ("frames_received", "frames_processed", "frames_rejected", "keyframes", "last_seq"):
            v = d.get(name, getattr(c, name))
            if type(v) is not int or v < -1 or v > 2**62:
                raise ValueError(f"counter {name} is {v!r}, expected an integer")
            setattr(c, name, v)
        c.last_error = str(d.get("last_error", ""))[:1000]
        return c


class Session:
    """One map, its queue and worker, and (when it has a directory) its frame log and snapshots.

    Three sequence numbers: ``accepted_seq`` (the last frame admitted to the queue; a new frame must be
    after it), ``applied_seq`` (the last frame the worker finished: what a snapshot holds) and
    ``counters.last_seq`` (applied *and* durable: what a client resumes after).
    """

    def __init__(self, sid: str, name: str, owner: str, mapper: Mapper, manager: SessionManager,
                 directory: Path | None = None, log: FrameLog | None = None, last_seq: int = -1):
        self.id, self.name, self.owner = sid, name, owner
        self.mapper = mapper
        # a run-ahead copy of the keyframe test, stepped in accept order (under seq_lock): which queued
        # frames to decode in advance (None: the map needs every frame decoded)
        self._predictor = mapper.keyframe_predictor() if isinstance(mapper, SkipsByPose) else None
        config = getattr(mapper, "config", None)   # the engine's MapConfig; --mapper noop has none
        self.depth_source = str(getattr(config, "depth_source", ""))
        self.manager = manager
        self.directory = directory
        self.log = log
        self.lock = threading.RLock()          # held by the writer per frame and by readers
        self.seq_lock = threading.Lock()
        self.counters = Counters(last_seq=last_seq)
        self.accepted_seq = self.applied_seq = last_seq
        self.current_pose: torch.Tensor | None = None  # [4, 4] camera-to-world of the last applied frame (viewer)
        self.state = "open"
        self.created = time.time()
        self.memory_bytes = 0
        self.resident_bytes = 0
        self.recovery: dict = {}
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._depth = 0
        self._unanswered = 0                            # accepted, not answered yet (queued or awaiting fsync)
        self._log_failed: LogWriteError | None = None   # refuse the queued frames after a failed append
        # frames refused and not in the log (its write failed): a note with the next record counts them
        self._unlogged = {"rejected": 0, "last_error": ""}
        self._processed_times: collections.deque[float] = collections.deque(maxlen=64)
        self._views = ViewKeeper()             # what queries search (query_view.py); no view: not queried lately
        self._view_used = 0.0                  # monotonic time of the last query_view()
        self._applying = False                 # the worker holds the lock for a frame (readers: use the view)
        self._progress = threading.Condition()   # notified after every frame the worker finished
        self.slots = asyncio.Semaphore(manager.settings.queue_size)   # bound to the service loop
        self._idle = threading.Event()
        self._idle.set()
        self._snapshot_lock = threading.Lock()          # one snapshot of this session at a time
        # a snapshot copies the map's big tensors outside the lock while frames go on changing the map:
        # state_dict(copy=False) (the engine's) defers their copy, copy-on-write; other mappers copy all
        self._deferred_ok = _takes_copy_flag(mapper)
        self.snapshot_timing: dict = {}                  # the last snapshot's times (ms): lock hold, copy done
        self.snapshot_seq = last_seq                    # applied_seq of the last durable snapshot
        self.snapshot_keyframes = 0                     # counters.keyframes at that snapshot
        self.snapshot_time = time.monotonic()
        self.last_used = time.monotonic()                # the last request that named this session
        self._refresh_counts()
        if log is not None:
            log.on_repaired = self._log_repaired
        self.worker = threading.Thread(target=self._run, name=f"session-{sid}", daemon=True)
        self.worker.start()

    @property
    def key(self) -> str:
        """Where the manager keeps it and the name of its folder: ids are per API key."""
        return namespaced(self.owner, self.id)

    # -- writer side -----------------------------------------------------------------------------
    @property
    def queue_depth(self) -> int:
        """Frames accepted and not answered yet: queued, being applied, or waiting for their fsync. 0 means
        ``counters.last_seq`` is final for now (what a resuming client waits for)."""
        return self._unanswered

    @property
    def frames_queued(self) -> int:
        """Frames accepted and not applied yet (the worker's backlog; ``queue_depth`` adds those awaiting fsync)."""
        return self._depth

    @property
    def durable(self) -> bool:
        """True when acknowledged frames are fsynced (a log under --fsync always / batch)."""
        return self.log is not None and self.log.durable

    def accept(self, seq: int, frame: FrameSource, done: Callable[[FrameResult], None],
               record: bytes | None = None, released: Callable[[], None] | None = None,
               pose: torch.Tensor | None = None, header: Callable[[], bytes] | None = None) -> None:
        """Check the sequence number, count the frame, start decoding it (a decoder runs in the decode
        pool) and queue it; ``done(result)`` is called once the frame is applied or refused and, when
        ``record`` (its bytes as received) is given and the session has a log, once the record is durable.
        ``released()`` is called (before ``done``) as soon as the worker is done with the frame: the
        caller's queue slot, released there, does not wait for the fsync (the stream keeps flowing while
        the acks of the last frames wait for their group commit).

        ``pose``: the frame's validated pose, read from its header (``codec.frame_pose``). With it, and a
        map whose keyframe test needs only the pose (``mappers.SkipsByPose``), a frame that the keyframe
        test skips is never decoded: the decoder starts now only when a run-ahead copy of the keyframe
        test (:attr:`_predictor`) guesses a keyframe, and the worker decides on the map's own test.
        ``header()`` (with ``record``): the record to log instead of ``record`` when that test skips the
        frame, i.e. the frame without its image and perception bytes (``codec.header_record``): replaying a
        skipped frame needs only its pose (:meth:`SessionManager._recover` runs the same test first).

        The caller holds a slot (``await session.slots.acquire()``); ``released`` (or else ``done``)
        releases it.
        """
        if self.state == "evicted":   # unloaded while idle: the client reconnects, the next call reloads it
            raise ServiceError("UNAVAILABLE", 503, f"session {self.id!r} was unloaded while idle; retry")
        if self.state != "open":
            raise ServiceError("FAILED_PRECONDITION", 409, f"session {self.id!r} is {self.state}")
        self.last_used = time.monotonic()
        seq = int(seq)
        if self.log is not None and self.log.broken is not None:   # refused before counting or queueing
            self.log.request_repair()
            raise ServiceError(
                "UNAVAILABLE", 503,
                f"session {self.id!r}: {self.log.broken.strerror}; frames are refused until the log is rewritten "
                f"(tried again at each frame); resume after the session's last_seq ({self.counters.last_seq})")
        with self.seq_lock:
            if seq <= self.accepted_seq:
                raise ServiceError(
                    "FAILED_PRECONDITION", 409,
                    f"seq {seq} is not after the last accepted seq {self.accepted_seq} "
                    "(repeated or out of order)", "seq",
                )
            self.accepted_seq = seq
            self.counters.frames_received += 1
            self._depth += 1
            self._unanswered += 1
            self._idle.clear()
            predicted = None
            if pose is not None and self._predictor is not None:
                predicted = self._predictor.is_keyframe(pose)
                self._predictor.commit(pose, predicted)
            fut: cf.Future | None
            if isinstance(frame, Frame):
                fut = cf.Future()
                fut.set_result(frame)
            elif predicted is False:
                fut = None            # decoded by the worker only if the guess was wrong
            else:
                fut = self.manager.decode_pool.submit(frame)
            self._queue.put(Work(seq, fut, time.perf_counter(), done, record, released=released, pose=pose,
                                 decoder=None if isinstance(frame, Frame) else frame, predicted=predicted,
                                 header=header))

    def _run(self) -> None:
        lower_thread_priority(self.manager.settings.ingest_nice)   # queries first (REST threads keep nice 0)
        metrics = self.manager.metrics
        torch_threads = TorchThreads()   # the process's count, before a numba kernel in this thread moves it
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            torch_threads.restore()
            start = time.perf_counter()
            wait_ms = (start - item.enqueued) * 1e3
            result = FrameResult(item.seq, queue_wait_ms=wait_ms)
            logged = counted = False
            outcome: bool | None = None   # the keyframe test passed / skipped it; None when refused
            try:
                if self._log_failed is not None:
                    raise self._log_failed
                self.check_memory()
                # the keyframe test on the pose alone (the worker is the map's only writer, so it holds
                # until the frame is applied): a frame it skips is never decoded
                skip = item.pose is not None and self._predictor is not None and not self.mapper.keyframe_due(item.pose)
                if skip:
                    if item.decoded is not None:
                        item.decoded.cancel()   # guessed a keyframe: the decode pool's work is wasted
                    frame = None
                else:
                    frame = item.frame()
                t_dec = time.perf_counter()
                with self.lock:
                    self._applying = True
                    if self.log is not None and item.record is not None:
                        note = dict(self._unlogged) if self._unlogged["rejected"] else None
                        # a skipped frame's images are never read again (recovery skips it on its pose too):
                        # its header alone is logged, not the frame's bytes
                        record = item.header() if skip and item.header is not None else item.record
                        self.log.append(item.seq, record, note)    # write-ahead: before the map changes
                        logged = True
                        if note:
                            self._unlogged = {"rejected": 0, "last_error": ""}
                    # applied_seq and the counters move together: a snapshot copies them with the map
                    self.applied_seq = item.seq
                    self.counters.frames_processed += 1
                    counted = True
                    revision = getattr(self.mapper, "revision", 0)
                    try:
                        report = self.mapper.skip_frame(item.pose) if skip else self.mapper.add_frame(frame)
                    except BaseException:
                        self.counters.frames_rejected += 1   # replaying its record refuses it again
                        raise
                    self.counters.keyframes += bool(report.keyframe)
                    pose = item.pose if item.pose is not None else getattr(frame, "pose", None)
                    if pose is not None:
                        self.current_pose = pose  # the stream's current camera (keyframe or not)
                    if not skip:
                        self._refresh_counts()   # a skipped frame changes no count
                        self._publish_view(revision)
                    faults.hit("applied")
                outcome = not skip   # what the keyframe test decided (the guess is checked against it)
                result.keyframe = bool(report.keyframe)
                result.reference_only = bool(getattr(report, "reference_only", False))
                result.note = str(getattr(report, "note", ""))[:512]
                result.status = FrameStatus.APPLIED if result.keyframe else FrameStatus.SKIPPED
                timings = dict(report.timings_ms)
                timings.setdefault("decode_wait", (t_dec - start) * 1e3)
                if metrics is not None:
                    metrics.observe_frame(timings, wait_ms)
            except LogWriteError as exc:   # disk full / I/O error: not applied, the client may send it again
                item.decoded is None or item.decoded.cancel()
                if self._log_failed is None:
                    log.error("session %s: %s", self.id, exc)
                    self._log_failed = exc
                result.reject(exc.status, "", f"frame log: {exc.strerror}; the frame was not applied, send it "
                                               "again once the disk works (resume after the session's last_seq)")
            except MemoryCapReached as exc:   # queued before the cap was reached: acked, not applied
                item.decoded is None or item.decoded.cancel()
                result.reject("RESOURCE_EXHAUSTED", exc.field, exc.message)
            except FrameError as exc:
                result.reject("RESOURCE_EXHAUSTED" if isinstance(exc, FrameTooLarge) else "INVALID_ARGUMENT",
                              exc.field, str(exc))
            except EmbeddingSpaceError as exc:
                result.reject("INVALID_ARGUMENT", "perception.embedding_space", str(exc))
            except Exception as exc:  # noqa: BLE001 - a bug must not kill the worker
                log.exception("session %s: frame %d failed", self.id, item.seq)
                result.reject("INTERNAL", "", f"internal error: {type(exc).__name__}: {exc}")
            self._applying = False
            if self._predictor is not None and outcome is not item.predicted:
                # the run-ahead guess went wrong (a refused keyframe, a frame without a pose): start it
                # again from the map's keyframe test; frames queued since may be guessed wrong once more,
                # which costs a decode in this thread or a wasted one, never a different map
                with self.seq_lock:
                    self._predictor = self.mapper.keyframe_predictor()
            retry = self._log_failed is not None and not logged
            with self.lock:   # the counters a snapshot copies move with the map
                if result.status is FrameStatus.REJECTED:
                    self.counters.frames_rejected += not counted
                    self.counters.last_error = f"seq {item.seq}: {result.error}"[:1000]
                    if not logged and item.record is not None:
                        self._count_unlogged(item.seq, retry)
                self.counters.frames_processed += not counted
            now = time.perf_counter()
            self._processed_times.append(now)
            with self.seq_lock:
                self._depth -= 1
                result.queue_depth = self._depth
                if self._depth == 0 and self._log_failed is not None:
                    # every frame queued after the failed append was refused: the client resends from
                    # applied_seq + 1, the log and the map agree
                    self.accepted_seq = self.applied_seq
                    self._log_failed = None
            with self._progress:   # a query batch waiting for the stream to catch up (wait_ingest)
                self._progress.notify_all()
            if item.released is not None:
                try:
                    item.released()
                except Exception:  # noqa: BLE001
                    log.exception("session %s: release callback failed", self.id)
            result.processing_ms = (now - start) * 1e3
            result.num_gaussians = self.num_gaussians
            result.codebook_size = self.codebook_size
            result.frames_processed = self.counters.frames_processed
            if metrics is not None:
                metrics.frames.labels(result.status.name).inc()
            # answers leave in order, each after the records before it are durable (a refused frame too:
            # it must not move last_seq past a frame still waiting for its fsync)
            finish = functools.partial(self._durable, item, result, logged, not retry)
            if self.log is not None:
                self.log.when_durable(finish)
            else:
                finish(None)

    def _count_unlogged(self, seq: int, retry: bool) -> None:
        """A frame refused without its record in the log (caller holds the lock). Refused for good (bad
        frame, memory cap): a note at its seq says so, and the frame counts as handled (``applied_seq``;
        a resuming client goes on after it). Refused because the log cannot be written (``retry``): the
        count waits for the next record that can be written."""
        self._unlogged = {"rejected": self._unlogged["rejected"] + 1, "last_error": self.counters.last_error}
        if retry or self.log is None or seq < self.log.last_seq:
            return
        try:
            self.log.append_note(seq, self._unlogged)
        except LogWriteError as exc:   # the disk failed meanwhile: counted with the next record
            log.warning("session %s: %s", self.id, exc)
            return
        self._unlogged = {"rejected": 0, "last_error": ""}
        self.applied_seq = max(self.applied_seq, seq)

    def _durable(self, item: Work, result: FrameResult, logged: bool, advance: bool, error: OSError | None) -> None:
        """The records up to this frame's are on disk (or the fsync failed): advance the resume point, answer."""
        if error is not None:   # not durable: last_seq stays before it (a repair of the log moves it on)
            msg = (f"frame log fsync failed ({error.strerror or error}): the frame is not durable, last_seq stays "
                   f"at {self.counters.last_seq}; frames are refused until the log is rewritten, then resume after "
                   "the session's last_seq")
            if logged:
                result.reject("UNAVAILABLE", "", msg)
            with self.lock:
                self.counters.last_error = f"seq {item.seq}: {msg}"[:1000]
        result.durable = logged and error is None and self.log.durable
        if advance and error is None and item.seq > self.counters.last_seq:
            self.counters.last_seq = item.seq
        faults.hit("acked")
        with self.seq_lock:
            self._unanswered -= 1
            if self._unanswered == 0:
                self._idle.set()
        try:
            item.done(result)
        except Exception:  # noqa: BLE001
            log.exception("session %s: ack callback failed", self.id)

    def _log_repaired(self, durable_seq: int) -> None:
        """The log was rewritten after a failed fsync and is durable up to ``durable_seq`` (committer thread):
        the frames applied up to there are durable now, though their acks said UNAVAILABLE."""
        with self.lock:
            seq = min(durable_seq, self.applied_seq)
            if seq > self.counters.last_seq:
                self.counters.last_seq = seq
        log.warning("session %s: frame log repaired, last_seq %d", self.id, self.counters.last_seq)

    def _refresh_counts(self) -> None:
        s = self.mapper.stats()
        self.num_gaussians = int(s.get("num_gaussians", s.get("gaussians", 0)))
        self.codebook_size = int(s.get("codebook_size", 0))
        mem = s.get("memory") or {}
        self.memory_bytes = int(mem.get("geometry_bytes", 0) or 0) + int(mem.get("semantic_bytes", 0) or 0)
        # buffers at capacity, keyframe grids and the engine's search cache (a mapper without it: the live rows)
        resident = getattr(self.mapper, "resident_bytes", None)
        self.resident_bytes = max(int(resident()) if callable(resident) else 0, self.memory_bytes)
        self.semantic_bytes = int(mem.get("semantic_bytes", 0) or 0)
        self.embedding_space = str(s.get("embedding_space") or "")

    @property
    def memory_cap_bytes(self) -> int:
        """The ``--session-memory-mb`` cap in bytes (0 = none)."""
        return int(self.manager.settings.session_memory_mb * 1024 * 1024)

    @property
    def held_bytes(self) -> int:
        """What the cap compares: what the map holds (``mapper.resident_bytes()``, after each frame: its
        buffers at capacity, keyframe grids and search cache; at least the live rows
        :attr:`memory_bytes`) and the query view's own copy of it (:attr:`view_bytes`, while queried)."""
        return self.resident_bytes + self.view_bytes

    @property
    def memory_capped(self) -> bool:
        """True once :attr:`held_bytes` (the map and its query view) is over the cap."""
        cap = self.memory_cap_bytes
        return bool(cap) and self.held_bytes > cap

    def check_memory(self) -> None:
        """Raise :class:`MemoryCapReached` when the map is over the cap (measured after each frame)."""
        if self.memory_capped:
            raise MemoryCapReached(self)

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Wait until every accepted frame is applied (or refused) and answered; False on timeout."""
        return self._idle.wait(timeout)

    def stop(self) -> None:
        self._queue.put(_STOP)
        self.worker.join(timeout=30)
        if self.log is not None:
            self.log.close()

    # -- reader side -----------------------------------------------------------------------------
    def wait_ingest(self, depth: int, timeout: float) -> float:
        """Wait (at most ``timeout`` s) until at most ``depth`` frames are queued: a query batch lets a stream
        that fell behind catch up (``--query-yield-ms``). Returns the seconds waited."""
        if self._depth <= depth or timeout <= 0:
            return 0.0
        t0 = time.monotonic()
        deadline = t0 + timeout
        with self._progress:
            while self._depth > depth and self.state == "open":
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._progress.wait(left)
        return time.monotonic() - t0

    @property
    def _view(self) -> MapView | None:
        """The current query view (None: the session is not being queried)."""
        return self._views.view

    def _publish_view(self, revision_before: int) -> None:
        """After a frame moved the map from ``revision_before`` (the worker, under the lock): refresh the view
        for the queries, if the session is being queried (drop the view of a session no query has read for
        ``IDLE_S``). Only the rows the frame changed are copied where the keeper can (query_view.py)."""
        view = self._views.view
        if view is None or view.revision == self.mapper.revision:
            return
        if time.monotonic() - self._view_used > IDLE_S:
            self._views.drop()
            return
        try:   # queries read the old copy meanwhile
            self._views.refresh(self.mapper, revision_before)
        except Exception:  # noqa: BLE001 - e.g. out of memory: the frame is applied, the next query copies
            self._views.drop()
            log.exception("session %s: cannot copy the map for queries", self.id)

    def query_view(self) -> MapView | None:
        """The map as queries read it: an immutable copy of its query arrays (:mod:`.query_view`), never
        waiting for a keyframe being applied (the copy of the map before it is used meanwhile; every
        acknowledged keyframe is in it). None where queries must read the live map under the lock
        (``--no-query-snapshot``, or a map that a view does not cover)."""
        if not self.manager.settings.query_snapshot:
            return None
        self._view_used = time.monotonic()
        view = self._view
        if view is not None and (self._applying or view.revision == self.mapper.revision):
            return view
        with self.lock:   # no view yet, or the map changed outside a frame: copy it now
            view = self._views.view
            if view is None or view.revision != self.mapper.revision:
                if viewable(self.mapper):
                    view = self._views.full(self.mapper)
                else:
                    self._views.drop()
                    view = None
            return view

    @property
    def view_bytes(self) -> int:
        """Memory of the query views: the current one's buffer and the spare one kept to refresh in place,
        headroom included (0 without a view)."""
        return self._views.nbytes

    def fps(self) -> float:
        t = list(self._processed_times)
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) >= 2 and t[-1] > t[0] else 0.0

    @property
    def gravity(self) -> list[float] | None:
        """The map's gravity direction (MapConfig.gravity: the CreateSession option or the server's config)."""
        g = getattr(getattr(self.mapper, "config", None), "gravity", None)
        return None if g is None else [float(v) for v in g]

    @property
    def variant(self) -> str:
        """The map's variant ("fast" or "full": the CreateSession option)."""
        v = getattr(getattr(self.mapper, "config", None), "variant", "fast")
        return v if isinstance(v, str) else "fast"

    @property
    def map_config(self) -> dict[str, str]:
        """The map's semantic storage layout: the value of each field a session may choose
        (``validation.SESSION_MAP_CONFIG``: the CreateSession option or the server's setting); {} for a
        mapper without a MapConfig (``--mapper noop``)."""
        return map_config_of(self.mapper)

    def info(self) -> dict:
        c = self.counters
        with self.lock:
            stats = self.mapper.stats()
        return {
            "session_id": self.id, "name": self.name, "state": self.state,
            "frames_received": c.frames_received, "frames_processed": c.frames_processed,
            "frames_rejected": c.frames_rejected, "keyframes": c.keyframes, "last_seq": c.last_seq,
            "num_gaussians": self.num_gaussians, "codebook_size": self.codebook_size,
            "semantic_memory_bytes": self.semantic_bytes,
            "memory_bytes": self.memory_bytes, "resident_bytes": self.resident_bytes,
            "query_view_bytes": self.view_bytes,
            "query_view_refreshes": dict(self._views.stats),
            "gravity": self.gravity, "variant": self.variant, "map_config": self.map_config,
            "memory_cap_bytes": self.memory_cap_bytes,
            "memory_capped": self.memory_capped, "embedding_space": self.embedding_space,
            "depth_source": self.depth_source,
            "frames_per_s": round(self.fps(), 3), "queue_depth": self.queue_depth, "last_error": c.last_error,
            "created": self.created, "durable": self.durable, "snapshot_seq": self.snapshot_seq,
            "recovery": self.recovery, "map": _jsonable(stats),
        }

    # -- persistence -----------------------------------------------------------------------------
    def snapshot(self) -> Path:
        """Write a snapshot of the map as it is now and return its path once it is durable.

        The map's small state is copied under the session lock; its big tensors
        (``mapper.state_dict(copy=False)``, the engine's: deferred copies, copy-on-write) are copied just
        after, outside the lock, while queries and frames go on, those that change the map too (each saves
        the old values of the rows it overwrites first). Then it is serialised; it holds exactly the frames
        up to ``applied_seq``, and the counters of those frames. The log is rotated at the copy, so the
        snapshot covers whole segments. Never waits for the queue.
        """
        if self.directory is None:
            raise ServiceError("FAILED_PRECONDITION", 409, f"session {self.id!r} has no data directory")
        with self._snapshot_lock:
            t0 = time.perf_counter()
            with self.lock:
                state = self.mapper.state_dict(copy=False) if self._deferred_ok else self.mapper.state_dict()
                try:
                    seq = self.applied_seq
                    counters = self._counters_of_handled_frames(seq)
                    keyframes = self.counters.keyframes
                    segment = self.log.rotate() if self.log is not None else 0
                except BaseException:
                    release_deferred(state)   # else the map goes on saving rows for a copy nobody makes
                    raise
            t1 = time.perf_counter()
            try:
                state = _copy_tensors(state)
            except BaseException:
                release_deferred(state)
                raise
            self.snapshot_timing = {"lock_ms": (t1 - t0) * 1e3, "copy_ms": (time.perf_counter() - t0) * 1e3}
            meta = {"session_id": self.id, "name": self.name, "owner": self.owner, "created": self.created,
                    "applied_seq": seq, "log_segment": segment, "counters": counters, "saved": time.time()}
            try:
                path = save_snapshot(self.directory / f"snap-{seq + 1:020d}.snap", state, meta,
                                     before_rename=lambda _tmp: faults.hit("snapshot-write"))
                faults.hit("snapshot-durable")
            except OSError as exc:   # disk full / I/O error: the old snapshots and the log stay valid
                err = LogWriteError(exc, "cannot write the snapshot")
                raise ServiceError(err.status, 507 if err.status == "RESOURCE_EXHAUSTED" else 503,
                                   f"{err.strerror}; the previous snapshot and the frame log are intact") from None
            self.snapshot_seq, self.snapshot_keyframes = seq, keyframes
            self.snapshot_time = time.monotonic()
            self._prune_after_snapshot()
        return path

    def _counters_of_handled_frames(self, seq: int) -> dict:
        """The counters of the frames the worker finished, up to ``seq`` (caller holds the lock): not the
        queued ones (counted again when replayed or sent again), nor the refused ones that no log record
        counts yet (their note, written later, counts them)."""
        c, unlogged = self.counters, self._unlogged["rejected"]
        return dict(c.__dict__, frames_received=c.frames_processed - unlogged,
                    frames_processed=c.frames_processed - unlogged, frames_rejected=c.frames_rejected - unlogged,
                    last_seq=seq)

    def _prune_after_snapshot(self) -> None:
        """Keep the two newest snapshots; delete the log segments both cover (the older one, with the log
        after it, is the fallback when the newest is found corrupt at start)."""
        snaps = list_snapshots(self.directory)
        for old in snaps[2:]:
            old.unlink(missing_ok=True)
            faults.hit("prune")
        if len(snaps) >= 2 and self.log is not None:
            try:
                from embodiedsplat.io.snapshot import read_snapshot_meta

                segment = int(read_snapshot_meta(snaps[1]).get("meta", {}).get("log_segment", 0))
            except Exception:  # noqa: BLE001 - an unreadable fallback: keep the log
                log.warning("session %s: cannot read %s, the log is kept", self.id, snaps[1].name)
                return
            deleted = self.log.delete_segments_below(segment)
            if deleted:
                log.debug("session %s: deleted %d log segment(s) below %d", self.id, deleted, segment)

    def snapshot_due(self, every_s: float, every_keyframes: int) -> bool:
        if self.directory is None or self.applied_seq == self.snapshot_seq:
            return False
        if every_keyframes and self.counters.keyframes - self.snapshot_keyframes >= every_keyframes:
            return True
        return bool(every_s) and time.monotonic() - self.snapshot_time >= every_s


def map_config_of(mapper) -> dict[str, str]:
    """The values of the session-selectable MapConfig fields (``SESSION_MAP_CONFIG``) of ``mapper``'s config."""
    config = getattr(mapper, "config", None)
    if config is None:
        return {}
    return {name: str(getattr(config, name)) for name in SESSION_MAP_CONFIG if hasattr(config, name)}


def _takes_copy_flag(mapper) -> bool:
    """Whether ``mapper.state_dict`` takes ``copy=False`` (views of the live map: the engine's does)."""
    try:
        return "copy" in inspect.signature(mapper.state_dict).parameters
    except (TypeError, ValueError):
        return False


def _copy_tensors(state):
    """``state`` with every tensor copied to its own CPU storage, and every deferred copy made."""
    if isinstance(state, DeferredRows):
        return state.copy()
    if isinstance(state, torch.Tensor):
        return state.detach().to("cpu", copy=True)
    if isinstance(state, dict):
        return {k: _copy_tensors(v) for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(_copy_tensors(v) for v in state)
    return state


def lower_thread_priority(nice: int) -> None:
    """Add ``nice`` to the OS niceness of the calling thread (Linux schedules threads one by one; raising
    one's own niceness needs no privilege). Where the OS has no per-thread priority: nothing."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError:  # pragma: no cover - a platform without per-thread priorities
        log.debug("cannot lower the priority of thread %s", threading.current_thread().name)


def list_snapshots(directory: Path) -> list[Path]:
    """The snapshots of a session folder, newest (highest applied seq) first."""
    if directory is None or not directory.is_dir():
        return []
    snaps = [p for p in directory.iterdir() if SNAPSHOT_NAME.fullmatch(p.name) and not p.is_symlink() and p.is_file()]
    return sorted(snaps, key=lambda p: p.name, reverse=True)


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    try:
        return float(value)
    except (TypeError, ValueError):
        return str(value)


class SessionManager:
    """All sessions of the process. Create it inside the service's running event loop.

    ``decode_record`` turns a frame log record (a frame's bytes as received) back into an engine frame;
    it is the gRPC layer's decoder, given by the process (``app.py``). Without it nothing is logged and
    sessions are not recovered from their logs (snapshots only). ``record_pose`` (``codec.record_pose``)
    reads a record's validated pose from its header (None: none): recovery then runs the keyframe test on
    it first, as the live session did, and a frame the test skips is counted without being decoded (its
    record may be a header only, ``codec.header_record``).
    """

    def __init__(self, settings: Settings, mapper_factory: MapperFactory, perception=None, metrics=None,
                 decode_record: Callable[[bytes], Frame] | None = None,
                 record_pose: Callable[[bytes], torch.Tensor | None] | None = None):
        self.settings = settings
        self.rate_limiter = KeyRateLimiter(settings.key_requests_per_s, settings.key_burst)   # REST and gRPC
        self.mapper_factory = mapper_factory        # () -> Mapper;  .from_state(state) -> Mapper
        self.perception = perception
        # query prompts: a bounded LRU of the encoder's embeddings, misses of concurrent requests batched
        self.text_cache = (TextEmbeddingCache(perception, settings.text_cache_size)
                           if perception is not None and hasattr(perception, "encode_text") else None)
        self.metrics = metrics
        self.decode_record = decode_record
        self.record_pose = record_pose
        self.sessions: dict[str, Session] = {}
        self.lock = threading.Lock()
        self.draining = False
        self.decode_pool = cf.ThreadPoolExecutor(settings.decode_threads, thread_name_prefix="decode",
                                                 initializer=lower_thread_priority, initargs=(settings.ingest_nice,))
        self._stop = threading.Event()
        self._snapshotter: threading.Thread | None = None
        self.evicted: set[str] = set()       # sessions unloaded while idle (--idle-evict-s): on disk only
        self._reload_lock = threading.Lock()

    # -- files ---------------------------------------------------------------------------------------
    def session_dir(self, sid: str, owner: str = "") -> Path:
        """The folder of session ``sid`` of key ``owner`` (``<owner>.<sid>``: ids are per key)."""
        if not _ID.fullmatch(sid):      # a path component from a client or from disk: never "..", "/", ...
            raise ServiceError("INVALID_ARGUMENT", 422, f"session id {sid!r} must match [A-Za-z0-9_-]{{1,64}}",
                               "session_id")
        if owner and not _OWNER.fullmatch(owner):
            raise ValueError(f"owner {owner!r} is not a key digest")
        return Path(self.settings.snapshot_dir) / namespaced(owner, sid)

    def _open_log(self, directory: Path, last_seq: int) -> FrameLog | None:
        if self.decode_record is None:
            return None
        s = self.settings
        return FrameLog(directory / LOG_DIR, s.fsync, s.fsync_batch_ms, int(s.log_segment_mb * 2**20), last_seq,
                        first_index=_segment_floor(directory))

    @property
    def max_record_bytes(self) -> int:
        return self.settings.max_message_bytes + 1024

    # -- lifecycle -----------------------------------------------------------------------------------
    def create(self, sid: str = "", name: str = "", api_key: str | None = None, depth_source: str = "",
               variant: str = "fast", gravity: list[float] | None = None,
               map_config: dict[str, str] | None = None) -> Session:
        """A new session; ``depth_source`` ("" = the server's default), ``variant`` ("full" gives it a
        full-variant map; the factory must take ``variant=``), ``gravity`` (a world direction for the
        structure prior, None = estimated; the factory must take ``gravity=``) and ``map_config`` (the
        semantic storage layout, validated by ``validation.check_map_config``; None = the server's; the
        factory must take ``map_config=``) are kept in its session file: the layout as the map has it, so
        a restart under other settings rebuilds the same map."""
        if self.draining:
            raise ServiceError("UNAVAILABLE", 503, "server is draining")
        if sid:
            self.session_dir(sid)   # validates the id
        with self.lock:
            if len(self.sessions) >= self.settings.max_sessions:
                raise ServiceError("RESOURCE_EXHAUSTED", 429,
                                   f"too many sessions ({self.settings.max_sessions} open)")
            sid = sid or secrets.token_hex(6)
            owner = key_owner(api_key)
            per_key = self.settings.max_sessions_per_key
            if owner and self._sessions_of(owner) >= per_key:
                raise QuotaExceeded("session_id", f"this API key has {per_key} sessions open",
                                    "max_sessions_per_key", per_key)
            if namespaced(owner, sid) in self.sessions:   # only this key's own ids
                raise ServiceError("ALREADY_EXISTS", 409, f"session {sid!r} already exists", "session_id")
            directory = self.session_dir(sid, owner)
            if directory.exists():   # a closed session's snapshot (Close with snapshot): not a new session
                raise ServiceError("ALREADY_EXISTS", 409, f"session {sid!r} has data on this server "
                                   "(restart to restore it, or pick another id)", "session_id")
            mapper = self._new_mapper(depth_source, variant, gravity, map_config)   # first: its layout is kept
            try:
                directory.mkdir(parents=True)
                _write_json(directory / SESSION_FILE, {"session_id": sid, "name": name, "owner": owner,
                                                       "created": time.time(), "depth_source": depth_source,
                                                       "variant": variant,
                                                       "gravity": None if gravity is None else [float(v) for v in gravity],
                                                       "map_config": map_config_of(mapper) or dict(map_config or {})})
                log_ = self._open_log(directory, -1)
            except OSError as exc:
                shutil.rmtree(directory, ignore_errors=True)
                raise ServiceError("UNAVAILABLE", 503, f"cannot create the session's files: {exc}") from None
            session = Session(sid, name, owner, mapper, self, directory, log_)
            self.sessions[session.key] = session
        log.info("session %s created", sid)
        return session

    def _sessions_of(self, owner: str) -> int:
        """How many sessions key ``owner`` holds: loaded ones (those restored from disk at start
        included) and those unloaded while idle, which come back on their next request."""
        loaded = sum(s.owner == owner for s in self.sessions.values())
        return loaded + sum(split_key(k)[0] == owner for k in self.evicted if k not in self.sessions)
    def _new_mapper(self, depth_source: str = "", variant: str = "fast", gravity: list[float] | None = None,
                    map_config: dict[str, str] | None = None) -> Mapper:
        """A new map; a session's ``depth_source`` ("" = the default), ``variant`` ("fast" = the
        default), ``gravity`` (None = the default) and ``map_config`` (None or {} = the default) options go
        to factories that take them."""
        kwargs = {} if variant == "fast" else {"variant": variant}
        if gravity is not None:
            kwargs["gravity"] = [float(v) for v in gravity]
        if map_config:
            kwargs["map_config"] = dict(map_config)
        return self.mapper_factory(depth_source, **kwargs) if depth_source else self.mapper_factory(**kwargs)

    def get(self, sid: str, api_key: str | None = None) -> Session:
        key = namespaced(key_owner(api_key), sid)
        session = self.sessions.get(key)
        if session is None and key in self.evicted:
            session = self._reload(key)
        if session is None or not self._visible(session, api_key):
            raise not_found(sid)
        session.last_used = time.monotonic()
        return session

    def _visible(self, session: Session, api_key: str | None) -> bool:
        # a session created with a key stays that key's, also after a restart without --api-keys
        return session.owner == key_owner(api_key) if (self.settings.api_keys or session.owner) else True

    def list(self, api_key: str | None = None) -> list[Session]:
        for key in sorted(self.evicted):   # listing reloads the caller's unloaded sessions
            owner, sid = split_key(key)
            if owner == key_owner(api_key):
                try:
                    self.get(sid, api_key)
                except ServiceError:
                    pass
        return [s for s in list(self.sessions.values()) if self._visible(s, api_key)]

    # -- idle eviction -------------------------------------------------------------------------------
    def evict(self, session: Session) -> bool:
        """Snapshot an idle session and free its memory; its next request reloads it. False when busy."""
        if session.state != "open" or not session.wait_idle(0):
            return False
        with self._reload_lock:             # a get() of this id waits here until it is unloaded
            with self.lock:
                if self.sessions.get(session.key) is not session:
                    return False
                session.state = "evicted"   # frames from here on: UNAVAILABLE, the client retries
                self.sessions.pop(session.key)
                self.evicted.add(session.key)
            try:
                session.wait_idle(self.settings.drain_timeout_s)
                if session.applied_seq != session.snapshot_seq or not list_snapshots(session.directory):
                    session.snapshot()
                session.stop()
            except Exception:   # noqa: BLE001 - cannot snapshot (disk full): keep it in memory
                log.exception("cannot unload session %s; it stays loaded", session.id)
                with self.lock:
                    session.state = "open"
                    self.evicted.discard(session.key)
                    self.sessions[session.key] = session
                return False
        log.info("session %s unloaded after %.0f s idle", session.id, self.settings.idle_evict_s)
        return True

    def _reload(self, key: str) -> Session | None:
        """Load the unloaded session under ``key`` (:func:`namespaced`) again from its folder."""
        with self._reload_lock:
            if key in self.sessions:
                return self.sessions[key]
            if key not in self.evicted:
                return None
            if len(self.sessions) >= self.settings.max_sessions:
                raise ServiceError("RESOURCE_EXHAUSTED", 429, f"too many sessions loaded "
                                   f"({self.settings.max_sessions}); session {split_key(key)[1]!r} is unloaded, retry later")
            try:
                session = self._recover(self.session_dir(*reversed(split_key(key))))
            except UnprovenLog as exc:   # the disk fails: its files stay as they are, a later request retries
                raise ServiceError("UNAVAILABLE", 503, f"session {split_key(key)[1]!r} cannot be reloaded: {exc}") from None
            with self.lock:
                self.sessions[key] = session
                self.evicted.discard(key)
        log.info("session %s reloaded", key)
        return session

    def close(self, sid: str, api_key: str | None = None, snapshot: bool = False) -> Session:
        """Close a session: with ``snapshot`` its files stay (restored at the next start), else they go."""
        session = self.get(sid, api_key)
        session.state = "closed"
        if not session.wait_idle(self.settings.drain_timeout_s):
            log.warning("session %s: queue not drained in %.0f s; the snapshot holds frames up to seq %d",
                        sid, self.settings.drain_timeout_s, session.applied_seq)
        if snapshot:
            session.snapshot()
        session.stop()
        with self.lock:
            self.sessions.pop(session.key, None)
        if not snapshot and session.directory is not None:
            shutil.rmtree(session.directory, ignore_errors=True)
        log.info("session %s closed", sid)
        return session

    # -- background snapshots ------------------------------------------------------------------------
    def start_snapshotter(self, poll_s: float = 0.25) -> None:
        """Snapshot every session every ``--snapshot-every-s`` or ``--snapshot-every-keyframes`` keyframes;
        unload the sessions idle for ``--idle-evict-s``."""
        s = self.settings
        if not (s.snapshot_every_s or s.snapshot_every_keyframes or s.idle_evict_s) or self._snapshotter is not None:
            return

        def visit(session: Session) -> None:
            if s.idle_evict_s and time.monotonic() - session.last_used >= s.idle_evict_s:
                self.evict(session)
            elif session.state == "open" and session.snapshot_due(s.snapshot_every_s, s.snapshot_every_keyframes):
                try:
                    session.snapshot()
                except Exception:  # noqa: BLE001 - e.g. disk full: the log still has the frames
                    log.exception("background snapshot of session %s failed", session.id)

        def loop():
            # one call per session: no loop variable keeps a deleted session (and its map) alive while waiting
            while not self._stop.wait(poll_s):
                for key in list(self.sessions):
                    session = self.sessions.get(key)
                    if session is not None:
                        visit(session)
                    del session

        self._snapshotter = threading.Thread(target=loop, name="snapshotter", daemon=True)
        self._snapshotter.start()

    # -- recovery ------------------------------------------------------------------------------------
    def restore_all(self) -> list[str]:
        """Recover every session folder of ``<data_dir>/sessions``: its newest valid snapshot, then the
        frames of its log after it. Stale ``.tmp`` files are removed; what is found damaged is cut, logged
        and reported in the session's ``recovery``. At most ``--max-sessions`` are restored."""
        root = Path(self.settings.snapshot_dir)
        restored: list[str] = []
        if not root.is_dir():
            return restored
        for path in sorted(root.glob("*.snap")):   # the flat files of the version before the frame log
            if path.is_file() and not path.is_symlink():
                self._migrate_flat_snapshot(path)
        for path in sorted(root.iterdir()):
            if path.name.endswith(".tmp") and path.is_file():
                path.unlink(missing_ok=True)
                continue
            if not path.is_dir() or path.is_symlink():
                continue
            try:
                split_key(path.name)
            except ValueError:
                log.warning("skipping %s: not a session folder ([<key digest>.]<session id>)", path)
                continue
            if len(self.sessions) >= self.settings.max_sessions:
                log.error("not restoring session %s: --max-sessions %d reached (its files stay)", path.name,
                          self.settings.max_sessions)
                continue
            try:
                session = self._recover(path)
            except Exception as exc:  # noqa: BLE001
                log.error("cannot restore session %s: %s", path.name, exc)
                continue
            with self.lock:
                self.sessions[session.key] = session
            restored.append(session.id)
        return restored

    def _migrate_flat_snapshot(self, path: Path) -> None:
        """``sessions/[<owner>.]<id>.snap`` (one file per session, before the frame log) -> the session
        folder ``sessions/[<owner>.]<id>/`` with ``session.json`` and ``snap-<last seq + 1>.snap``. The old
        file is removed only once the new one is durable; a file that cannot be read is left as it is."""
        from embodiedsplat.io.snapshot import load_snapshot, save_snapshot

        try:
            owner, sid = split_key(path.stem)
            state, meta = load_snapshot(path, map_location="cpu")
            if not isinstance(meta, dict) or meta.get("session_id") != sid or meta.get("owner", "") != owner:
                raise ValueError("its header does not name this file's session and owner")
            counters = Counters.from_dict(meta.get("counters") or {})
            directory = self.session_dir(sid, owner)
            if directory.exists():
                raise ValueError(f"{directory.name}/ exists already")
            name = meta.get("name", "") if isinstance(meta.get("name", ""), str) else ""
            created = meta.get("created") if isinstance(meta.get("created"), (int, float)) else time.time()
            seq = counters.last_seq
            directory.mkdir(parents=True)
            _write_json(directory / SESSION_FILE, {"session_id": sid, "name": name[:256], "owner": owner,
                                                   "created": created})
            save_snapshot(directory / f"snap-{seq + 1:020d}.snap", state,
                          {"session_id": sid, "name": name[:256], "owner": owner, "created": created,
                           "applied_seq": seq, "log_segment": 0, "counters": dict(counters.__dict__),
                           "saved": time.time(), "migrated_from": path.name})
        except Exception as exc:  # noqa: BLE001 - never lose the old file over a failed migration
            log.error("cannot migrate the snapshot %s to a session folder: %s (left as it is)", path.name, exc)
            return
        path.unlink()
        log.info("session %s: migrated %s to %s/", sid, path.name, directory.name)

    def _recover(self, directory: Path) -> Session:
        owner, sid = split_key(directory.name)
        for tmp in directory.glob(".*.tmp"):
            tmp.unlink(missing_ok=True)
            log.info("session %s: removed the stale temp file %s", sid, tmp.name)
        if (directory / LOG_DIR).is_symlink():   # the log is written to: never outside the data dir
            raise ValueError(f"{directory / LOG_DIR} is a symlink")
        info = _read_session_file(directory / SESSION_FILE, sid)
        report: dict = {"snapshot": None, "skipped_snapshots": [], "replayed": 0, "replay_rejected": 0,
                        "dropped": [], "dropped_bytes": 0}
        mapper, counters, base = None, Counters(), -1
        for path in list_snapshots(directory):
            try:
                mapper, meta = self._load_snapshot(path, sid)
            except Exception as exc:  # noqa: BLE001 - a corrupt snapshot: fall back to the one before
                log.error("session %s: snapshot %s unusable (%s), falling back", sid, path.name, exc)
                report["skipped_snapshots"].append(f"{path.name}: {exc}")
                continue
            counters, base = Counters.from_dict(meta["counters"]), meta["applied_seq"]
            info = {**info, **{k: meta[k] for k in ("name", "created") if k in meta}}
            report["snapshot"] = path.name
            break
        if mapper is None:   # the session's own depth source (CreateSession option), as when it was created
            mapper = self._new_mapper(info["depth_source"], info["variant"], info["gravity"], info["map_config"])
        counters.last_seq = base
        last = base
        if self.decode_record is not None:
            from .framelog import read_log

            replay = read_log(directory / LOG_DIR, base, self.max_record_bytes, repair=True)
            report["dropped"], report["dropped_bytes"] = replay.dropped, replay.dropped_bytes
            for _seq, note in replay.notes:   # frames refused without a record: counted, nothing to apply
                n = note["rejected"]
                counters.frames_received += n
                counters.frames_processed += n
                counters.frames_rejected += n
                counters.last_error = note["last_error"] or counters.last_error
            by_pose = self.record_pose is not None and isinstance(mapper, SkipsByPose)
            for seq, payload in replay.records:
                counters.frames_received += 1
                counters.frames_processed += 1
                try:
                    # the live session's order: the keyframe test on the header pose, then decode if kept
                    pose = self.record_pose(payload) if by_pose else None
                    if pose is not None and not mapper.keyframe_due(pose):
                        outcome = mapper.skip_frame(pose)
                    else:
                        outcome = mapper.add_frame(self.decode_record(payload))
                    counters.keyframes += bool(outcome.keyframe)
                except Exception as exc:  # noqa: BLE001 - it failed live too (after its record was written)
                    counters.frames_rejected += 1
                    report["replay_rejected"] += 1
                    counters.last_error = f"seq {seq}: {exc}"
                    if not isinstance(exc, (FrameError, EmbeddingSpaceError)):
                        log.error("session %s: replay of frame %d failed: %s: %s", sid, seq, type(exc).__name__, exc)
                counters.last_seq = seq
                faults.hit("replay")
            report["replayed"] = len(replay.records)
            last = max(base, replay.last_seq)
            for msg in replay.dropped:
                log.error("session %s: log damage: %s", sid, msg)
        counters.last_seq = max(counters.last_seq, last)
        report["last_seq"] = counters.last_seq
        if info["owner"] != owner:   # the folder name says whose it is (it was created there)
            log.warning("session %s: %s names owner %r, its folder %r; the folder wins", sid, SESSION_FILE,
                        info["owner"], owner)
        log_ = self._open_log(directory, last)
        session = Session(sid, info["name"], owner, mapper, self, directory, log_, last_seq=counters.last_seq)
        session.counters = counters
        session.created = info["created"]
        session.snapshot_seq = base if report["snapshot"] else -1
        session.snapshot_keyframes = counters.keyframes if report["replayed"] == 0 else 0
        session.recovery = report
        log.info("session %s restored: snapshot %s, %d logged frame(s) replayed, last seq %d%s", sid,
                 report["snapshot"], report["replayed"], counters.last_seq,
                 f", DROPPED {len(report['dropped'])} damaged part(s)" if report["dropped"] else "")
        return session

    def _load_snapshot(self, path: Path, sid: str) -> tuple[Mapper, dict]:
        from embodiedsplat.io.snapshot import load_snapshot

        state, meta = load_snapshot(path, map_location="cpu")
        if not isinstance(meta, dict) or meta.get("session_id") != sid:
            raise ValueError(f"its header names session {meta.get('session_id') if isinstance(meta, dict) else meta!r}, "
                             f"not {sid!r}")
        seq = meta.get("applied_seq")
        if type(seq) is not int or f"snap-{seq + 1:020d}.snap" != path.name:
            raise ValueError(f"applied_seq {seq!r} does not match the file name")
        if not isinstance(meta.get("counters"), dict):
            raise ValueError("no counters")
        Counters.from_dict(meta["counters"])
        for key, kind in (("name", str), ("owner", str), ("created", (int, float))):
            if key in meta and not isinstance(meta[key], kind):
                raise ValueError(f"{key} is {meta[key]!r}")
        return self.mapper_factory.from_state(state), meta

    # -- shutdown ------------------------------------------------------------------------------------
    def drain(self, timeout: float) -> bool:
        """Stop accepting, wait for all queues to empty; True when everything drained in time."""
        self.draining = True
        deadline = time.monotonic() + timeout
        ok = True
        for s in list(self.sessions.values()):
            ok &= s.wait_idle(max(0.0, deadline - time.monotonic()))
        return ok

    def snapshot_all(self) -> list[Path]:
        paths = []
        for s in list(self.sessions.values()):
            try:
                paths.append(s.snapshot())
            except Exception:  # noqa: BLE001
                log.exception("snapshot of session %s failed", s.id)
        return paths

    def shutdown(self) -> None:
        self._stop.set()
        if self._snapshotter is not None:
            self._snapshotter.join(60)
        for s in list(self.sessions.values()):
            s.stop()
        self.decode_pool.shutdown(wait=False, cancel_futures=True)


def _segment_floor(directory: Path) -> int:
    """The highest log segment index a snapshot of the folder names: new segments start there or above, so
    a later pruning (which deletes below an older snapshot's index) never hits frames written after it."""
    from embodiedsplat.io.snapshot import read_snapshot_meta

    floor = 0
    for path in list_snapshots(directory):
        try:
            value = read_snapshot_meta(path).get("meta", {}).get("log_segment", 0)
        except Exception:  # noqa: BLE001 - an unreadable header names nothing
            continue
        if type(value) is int and 0 <= value < 10**8:
            floor = max(floor, value)
    return floor


def _write_json(path: Path, value: dict) -> None:
    """Atomically write a small JSON file (temp file, fsync, rename)."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    with open(tmp, "w") as f:
        json.dump(value, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_session_file(path: Path, sid: str) -> dict:
    """The session's name / owner / created, validated (defaults when the file is missing)."""
    out = {"name": "", "owner": "", "created": time.time(), "depth_source": "", "variant": "fast", "gravity": None,
           "map_config": {}}
    try:
        raw = json.loads(path.read_text()) if path.stat().st_size < 65536 else None
    except (OSError, ValueError):
        raw = None
    if not isinstance(raw, dict) or raw.get("session_id") != sid:
        log.warning("session %s: %s missing or invalid, name and owner unknown", sid, path.name)
        return out
    if isinstance(raw.get("name"), str) and len(raw["name"]) <= 256:
        out["name"] = raw["name"]
    if isinstance(raw.get("owner"), str) and re.fullmatch(r"[0-9a-f]{0,16}", raw["owner"]):
        out["owner"] = raw["owner"]
    if isinstance(raw.get("created"), (int, float)):
        out["created"] = float(raw["created"])
    if isinstance(raw.get("depth_source"), str) and len(raw["depth_source"]) <= 64:
        out["depth_source"] = raw["depth_source"]
    if raw.get("variant") in ("fast", "full"):
        out["variant"] = raw["variant"]
    g = raw.get("gravity")
    if isinstance(g, list) and len(g) == 3 and all(isinstance(v, (int, float)) and math.isfinite(v) for v in g) \
            and any(g):
        out["gravity"] = [float(v) for v in g]
    elif g is not None:
        log.warning("session %s: %s has an invalid gravity %r, not used", sid, path.name, g)
    layout = raw.get("map_config")
    try:   # a file of an older server has none: the server's layout, as it had then
        out["map_config"] = check_map_config(layout) if layout is not None else {}
    except ServiceError as exc:
        log.warning("session %s: %s has an invalid map_config (%s), the server's layout is used", sid, path.name,
                    exc.message)
    return out
