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
import hashlib
import logging
import queue
import re
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from embodiedsplat.errors import EmbeddingSpaceError, FrameError
from embodiedsplat.frame import Frame
from embodiedsplat.io.snapshot import load_snapshot, read_snapshot_meta, save_snapshot

from .errors import FrameTooLarge, ServiceError
from .mappers import Mapper, MapperFactory
from .settings import Settings

log = logging.getLogger("embodiedsplat.server")
_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")   # fullmatch: "$" also matches before a final newline
_STOP = object()


class MemoryCapReached(ServiceError):
    """The session's map is over ``--session-memory-mb``: new frames are refused (RESOURCE_EXHAUSTED)."""

    def __init__(self, session: Session):
        cap_mb = session.manager.settings.session_memory_mb
        super().__init__(
            "RESOURCE_EXHAUSTED", 507,
            f"session {session.id!r} reached its memory cap: the map holds {session.memory_bytes} bytes "
            f"({session.memory_bytes / 2**20:.2f} MiB), the cap is {cap_mb:g} MiB (--session-memory-mb); "
            "frames are refused, queries, render, export and snapshot still work", "session_memory_mb",
        )


def not_found(sid: str) -> ServiceError:
    return ServiceError("NOT_FOUND", 404, f"session {sid!r} does not exist")


def key_owner(api_key: str | None) -> str:
    """A stable, non-reversible id of the key that owns a session ("" when auth is off)."""
    return hashlib.sha256(api_key.encode()).hexdigest()[:16] if api_key else ""


class FrameStatus(enum.Enum):
    """What became of one frame (the names are the wire's ``FrameAck.Status`` names)."""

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

    def reject(self, code: str, field: str, error: str) -> None:
        self.status, self.code, self.field, self.error = FrameStatus.REJECTED, code, field, error


FrameSource = Frame | Callable[[], Frame]
"""A frame, or a decoder that makes one (run in the decode pool; raises FrameError for a bad frame)."""


def namespaced(owner: str, sid: str) -> str:
    """Where a session lives: ids are per key, so one key's ids tell nothing about another's (the same id
    may exist under two keys). Also the stem of its snapshot file ("." is never in an id)."""
    return f"{owner}.{sid}" if owner else sid


@dataclass
class Work:
    seq: int
    decoded: cf.Future                      # -> embodiedsplat.Frame (or raises FrameError)
    enqueued: float
    done: Callable[[FrameResult], None]     # thread-safe


@dataclass
class Counters:
    frames_received: int = 0
    frames_processed: int = 0
    frames_rejected: int = 0
    keyframes: int = 0
    last_seq: int = -1
    last_error: str = ""


class Session:
    def __init__(self, sid: str, name: str, owner: str, mapper: Mapper, manager: SessionManager):
        self.id, self.name, self.owner = sid, name, owner
        self.mapper = mapper
        self.manager = manager
        self.lock = threading.RLock()          # held by the writer per frame and by readers
        self.seq_lock = threading.Lock()
        self.counters = Counters()
        self.state = "open"
        self.created = time.time()
        self.memory_bytes = 0
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._depth = 0
        self._processed_times: collections.deque[float] = collections.deque(maxlen=64)
        self.slots = asyncio.Semaphore(manager.settings.queue_size)   # bound to the service loop
        self._idle = threading.Event()
        self._idle.set()
        self._refresh_counts()
        self.worker = threading.Thread(target=self._run, name=f"session-{sid}", daemon=True)
        self.worker.start()

    # -- writer side -----------------------------------------------------------------------------
    @property
    def queue_depth(self) -> int:
        return self._depth

    def accept(self, seq: int, frame: FrameSource, done: Callable[[FrameResult], None]) -> None:
        """Check the sequence number, count the frame, start decoding it (a decoder runs in the decode
        pool) and queue it; the worker calls ``done(result)`` once the frame is applied or refused.

        The caller holds a slot (``await session.slots.acquire()``); ``done`` releases it.
        """
        if self.state != "open":
            raise ServiceError("FAILED_PRECONDITION", 409, f"session {self.id!r} is {self.state}")
        seq = int(seq)
        with self.seq_lock:
            if seq <= self.counters.last_seq:
                raise ServiceError(
                    "FAILED_PRECONDITION", 409,
                    f"seq {seq} is not after the last accepted seq {self.counters.last_seq} "
                    "(repeated or out of order)", "seq",
                )
            self.counters.last_seq = seq
            self.counters.frames_received += 1
            self._depth += 1
            self._idle.clear()
            if isinstance(frame, Frame):
                fut: cf.Future = cf.Future()
                fut.set_result(frame)
            else:
                fut = self.manager.decode_pool.submit(frame)
            self._queue.put(Work(seq, fut, time.perf_counter(), done))

    def _run(self) -> None:
        metrics = self.manager.metrics
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            start = time.perf_counter()
            wait_ms = (start - item.enqueued) * 1e3
            result = FrameResult(item.seq, queue_wait_ms=wait_ms)
            try:
                self.check_memory()
                frame = item.decoded.result()
                t_dec = time.perf_counter()
                with self.lock:
                    report = self.mapper.add_frame(frame)
                    self._refresh_counts()
                result.keyframe = bool(report.keyframe)
                result.status = FrameStatus.APPLIED if result.keyframe else FrameStatus.SKIPPED
                timings = dict(report.timings_ms)
                timings.setdefault("decode_wait", (t_dec - start) * 1e3)
                if metrics is not None:
                    metrics.observe_frame(timings, wait_ms)
                self.counters.keyframes += result.keyframe
            except MemoryCapReached as exc:   # queued before the cap was reached: acked, not applied
                item.decoded.cancel()
                result.reject("RESOURCE_EXHAUSTED", exc.field, exc.message)
            except FrameError as exc:
                result.reject("RESOURCE_EXHAUSTED" if isinstance(exc, FrameTooLarge) else "INVALID_ARGUMENT",
                              exc.field, str(exc))
            except EmbeddingSpaceError as exc:
                result.reject("INVALID_ARGUMENT", "perception.embedding_space", str(exc))
            except Exception as exc:  # noqa: BLE001 - a bug must not kill the worker
                log.exception("session %s: frame %d failed", self.id, item.seq)
                result.reject("INTERNAL", "", f"internal error: {type(exc).__name__}: {exc}")
            if result.status is FrameStatus.REJECTED:
                self.counters.frames_rejected += 1
                self.counters.last_error = f"seq {item.seq}: {result.error}"
            now = time.perf_counter()
            self.counters.frames_processed += 1
            self._processed_times.append(now)
            with self.seq_lock:
                self._depth -= 1
                result.queue_depth = self._depth
                if self._depth == 0:
                    self._idle.set()
            result.processing_ms = (now - start) * 1e3
            result.num_gaussians = self.num_gaussians
            result.codebook_size = self.codebook_size
            result.frames_processed = self.counters.frames_processed
            if metrics is not None:
                metrics.frames.labels(result.status.name).inc()
            try:
                item.done(result)
            except Exception:  # noqa: BLE001
                log.exception("session %s: ack callback failed", self.id)

    def _refresh_counts(self) -> None:
        s = self.mapper.stats()
        self.num_gaussians = int(s.get("num_gaussians", s.get("gaussians", 0)))
        self.codebook_size = int(s.get("codebook_size", 0))
        mem = s.get("memory") or {}
        self.memory_bytes = int(mem.get("geometry_bytes", 0) or 0) + int(mem.get("semantic_bytes", 0) or 0)
        self.semantic_bytes = int(mem.get("semantic_bytes", 0) or 0)
        self.embedding_space = str(s.get("embedding_space") or "")

    @property
    def memory_cap_bytes(self) -> int:
        """The ``--session-memory-mb`` cap in bytes (0 = none)."""
        return int(self.manager.settings.session_memory_mb * 1024 * 1024)

    @property
    def memory_capped(self) -> bool:
        """True once the map (``stats()["memory"]`` geometry + semantic bytes) is over the cap."""
        cap = self.memory_cap_bytes
        return bool(cap) and self.memory_bytes > cap

    def check_memory(self) -> None:
        """Raise :class:`MemoryCapReached` when the map is over the cap (measured after each frame)."""
        if self.memory_capped:
            raise MemoryCapReached(self)

    def wait_idle(self, timeout: float | None = None) -> bool:
        return self._idle.wait(timeout)

    def stop(self) -> None:
        self._queue.put(_STOP)
        self.worker.join(timeout=30)

    # -- reader side -----------------------------------------------------------------------------
    def fps(self) -> float:
        t = list(self._processed_times)
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) >= 2 and t[-1] > t[0] else 0.0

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
            "memory_bytes": self.memory_bytes, "memory_cap_bytes": self.memory_cap_bytes,
            "memory_capped": self.memory_capped, "embedding_space": self.embedding_space,
            "frames_per_s": round(self.fps(), 3), "queue_depth": self._depth, "last_error": c.last_error,
            "created": self.created, "map": _jsonable(stats),
        }

    # -- persistence -----------------------------------------------------------------------------
    def snapshot(self, directory: Path) -> Path:
        self.wait_idle(self.manager.settings.drain_timeout_s)
        with self.lock:
            state = self.mapper.state_dict()
            c = self.counters
            meta = {
                "session_id": self.id, "name": self.name, "owner": self.owner, "created": self.created,
                "counters": dict(c.__dict__), "saved": time.time(),
            }
        return save_snapshot(Path(directory) / f"{namespaced(self.owner, self.id)}.snap", state, meta)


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
    """All sessions of the process. Create it inside the service's running event loop."""

    def __init__(self, settings: Settings, mapper_factory: MapperFactory, perception=None, metrics=None):
        self.settings = settings
        self.mapper_factory = mapper_factory        # () -> Mapper;  .from_state(state) -> Mapper
        self.perception = perception
        self.metrics = metrics
        self.sessions: dict[str, Session] = {}
        self.lock = threading.Lock()
        self.draining = False
        self.decode_pool = cf.ThreadPoolExecutor(settings.decode_threads, thread_name_prefix="decode")

    def create(self, sid: str = "", name: str = "", api_key: str | None = None) -> Session:
        if self.draining:
            raise ServiceError("UNAVAILABLE", 503, "server is draining")
        if sid and not _ID.fullmatch(sid):
            raise ServiceError("INVALID_ARGUMENT", 422, f"session id {sid!r} must match [A-Za-z0-9_-]{{1,64}}",
                               "session_id")
        with self.lock:
            if len(self.sessions) >= self.settings.max_sessions:
                raise ServiceError("RESOURCE_EXHAUSTED", 429,
                                   f"too many sessions ({self.settings.max_sessions} open)")
            sid = sid or secrets.token_hex(6)
            owner = key_owner(api_key)
            if namespaced(owner, sid) in self.sessions:   # only this key's own ids
                raise ServiceError("ALREADY_EXISTS", 409, f"session {sid!r} already exists", "session_id")
            session = Session(sid, name, owner, self.mapper_factory(), self)
            self.sessions[namespaced(owner, sid)] = session
        log.info("session %s created", sid)
        return session

    def get(self, sid: str, api_key: str | None = None) -> Session:
        session = self.sessions.get(namespaced(key_owner(api_key), sid))
        if session is None or not self._visible(session, api_key):
            raise not_found(sid)
        return session

    def _visible(self, session: Session, api_key: str | None) -> bool:
        # a session created with a key stays that key's, also after a restart without --api-keys
        return session.owner == key_owner(api_key) if (self.settings.api_keys or session.owner) else True

    def list(self, api_key: str | None = None) -> list[Session]:
        return [s for s in list(self.sessions.values()) if self._visible(s, api_key)]

    def close(self, sid: str, api_key: str | None = None, snapshot: bool = False) -> Session:
        session = self.get(sid, api_key)
        session.state = "closed"
        session.wait_idle(self.settings.drain_timeout_s)
        if snapshot:
            session.snapshot(self.settings.snapshot_dir)
        else:
            (self.settings.snapshot_dir / f"{namespaced(session.owner, sid)}.snap").unlink(missing_ok=True)
        session.stop()
        with self.lock:
            self.sessions.pop(namespaced(session.owner, sid), None)
        log.info("session %s closed", sid)
        return session

    def restore_all(self) -> list[str]:
        """Load every ``<data_dir>/sessions/*.snap``; corrupt files are logged and skipped."""
        restored = []
        for path in sorted(Path(self.settings.snapshot_dir).glob("*.snap")):
            try:
                head = read_snapshot_meta(path)
                meta = head.get("meta", {})
                sid = meta["session_id"]
                state, meta = load_snapshot(path, map_location="cpu")
                mapper = self.mapper_factory.from_state(state)
                with self.lock:
                    session = Session(sid, meta.get("name", ""), meta.get("owner", ""), mapper, self)
                    session.created = meta.get("created", session.created)
                    for k, v in meta.get("counters", {}).items():
                        setattr(session.counters, k, v)
                    self.sessions[namespaced(session.owner, sid)] = session
                restored.append(sid)
                log.info("session %s restored from %s", sid, path)
            except Exception:  # noqa: BLE001
                log.exception("cannot restore %s", path)
        return restored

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
                paths.append(s.snapshot(self.settings.snapshot_dir))
            except Exception:  # noqa: BLE001
                log.exception("snapshot of session %s failed", s.id)
        return paths

    def shutdown(self) -> None:
        for s in list(self.sessions.values()):
            s.stop()
        self.decode_pool.shutdown(wait=False, cancel_futures=True)
