"""The write-ahead frame log of one session: segmented files of length-prefixed, CRC32C-checked records.

Each record is one accepted frame's bytes exactly as the wire delivered them (images stay compressed),
appended in arrival order::

    segment  = header record*
    header   = b"ESFLOG1\\n" | prev_seq int64 | crc32c(magic + prev_seq) uint32      (20 bytes)
    record   = length uint32 | crc32c(length + seq + payload) uint32 | seq int64 | payload[length]

Bit 31 of ``length`` marks a *note* (a JSON payload, not a frame): the counts of frames the worker refused
without logging them (:func:`encode_note`), so recovery restores ``frames_received`` / ``frames_rejected``
exactly. A frame record's seq is after the record before it, a note's at or after it (a note written
with the next frame has that frame's seq and comes just before it).

``prev_seq`` is the seq of the record written just before the segment was opened (-1: none), so a
missing segment shows as a broken chain. Segments are named ``<index:08d>.seg``; a new one is opened at
start, when one is full and when a snapshot asks (:meth:`FrameLog.rotate`), so a snapshot covers whole
segments and can delete them.

Durability (``fsync``): ``always`` fsyncs every record before it counts as durable; ``batch`` (group
commit) has one thread fsync, at once, all the records written since its previous fsync began (the worker
never waits for an fsync; acks do); ``off`` never fsyncs
(a record is "durable" once the kernel has it: a process crash keeps it, a power cut may not). A failed
fsync never counts: see :class:`FrameLog` (the records after the last good fsync are rewritten).

Nothing here parses the payload: the log stores bytes.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import google_crc32c

from . import faults

log = logging.getLogger("embodiedsplat.server")

SEG_MAGIC = b"ESFLOG1\n"
_SEG_HEAD = struct.Struct("<qI")          # prev_seq, crc
SEG_HEADER_BYTES = len(SEG_MAGIC) + _SEG_HEAD.size
_REC_HEAD = struct.Struct("<IIq")         # length, crc, seq
REC_HEADER_BYTES = _REC_HEAD.size
_SEGMENT = re.compile(r"(\d{8})\.seg")
FSYNC_MODES = ("always", "batch", "off")
NOTE_BIT = 1 << 31
MAX_NOTE_BYTES = 4096

Durable = Callable[[OSError | None], None]   # called once the records written before it are durable


class LogWriteError(OSError):
    """An append failed (disk full, I/O error, read-only directory); the segment was cut back to its last
    whole record, so the log stays valid. ``status`` is the gRPC code name to answer with."""

    def __init__(self, exc: OSError, what: str):
        super().__init__(exc.errno, f"{what}: {exc.strerror or exc}")
        full = exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
        self.status = "RESOURCE_EXHAUSTED" if full else "UNAVAILABLE"


def _crc(length: int, seq: int, payload: bytes | memoryview) -> int:
    return google_crc32c.extend(google_crc32c.value(struct.pack("<Iq", length, seq)), payload)


def record_header(seq: int, payload: bytes | memoryview, note: bool = False) -> bytes:
    """The 16-byte header of a record of ``payload`` (its CRC computed over the payload in place)."""
    n = len(payload) | (NOTE_BIT if note else 0)
    return _REC_HEAD.pack(n, _crc(n, seq, payload), seq)


def encode_record(seq: int, payload: bytes, note: bool = False) -> bytes:
    return record_header(seq, payload, note) + payload


def encode_note(counts: dict) -> bytes:
    """A note's payload: ``{"rejected": n, "last_error": str}`` (n frames received and refused, unlogged)."""
    return json.dumps(counts, separators=(",", ":")).encode()[:MAX_NOTE_BYTES]


def decode_note(payload: bytes) -> dict:
    """A note's counts, validated (ValueError when it is not one)."""
    value = json.loads(payload)
    n = value.get("rejected") if isinstance(value, dict) else None
    if type(n) is not int or not 0 <= n <= 2**40:
        raise ValueError(f"not a note: {payload[:80]!r}")
    return {"rejected": n, "last_error": str(value.get("last_error", ""))[:1000]}


def segment_header(prev_seq: int) -> bytes:
    head = SEG_MAGIC + struct.pack("<q", prev_seq)
    return head + struct.pack("<I", google_crc32c.value(head))


def segment_index(path: Path) -> int | None:
    m = _SEGMENT.fullmatch(path.name)
    return int(m.group(1)) if m else None


def list_segments(directory: Path) -> list[tuple[int, Path]]:
    """(index, path) of the segments of ``directory``, oldest first (other files are ignored)."""
    if not directory.is_dir():
        return []
    # symlinks are not segments: a crafted link must not make recovery truncate a file outside the folder
    out = [(i, p) for p in directory.iterdir()
           if (i := segment_index(p)) is not None and not p.is_symlink() and p.is_file()]
    return sorted(out)


@dataclass
class SegmentScan:
    """What :func:`scan_segment` found in one file."""

    path: Path
    prev_seq: int | None = None               # None: the header itself is bad
    records: list[tuple[int, bytes]] = field(default_factory=list)   # (seq, payload), in order
    notes: list[tuple[int, dict]] = field(default_factory=list)      # (seq, counts) of the note records
    last_seq: int | None = None               # seq of the last valid record (frame or note), else prev_seq
    valid_bytes: int = 0                      # file offset after the last whole, valid record
    size: int = 0
    damage: str = ""                          # why the scan stopped before the end ("" = clean)


def scan_segment(path: Path, max_record_bytes: int) -> SegmentScan:
    """Read every valid record of a segment, stopping at the first torn / corrupt / out-of-order one
    (frame seqs increase strictly, starting after the header's ``prev_seq``; a note's may repeat the last)."""
    data = path.read_bytes()
    scan = SegmentScan(path, size=len(data))
    if len(data) < SEG_HEADER_BYTES or data[:len(SEG_MAGIC)] != SEG_MAGIC:
        scan.damage = "bad or torn segment header"
        return scan
    prev_seq, crc = _SEG_HEAD.unpack_from(data, len(SEG_MAGIC))
    if google_crc32c.value(data[:len(SEG_MAGIC) + 8]) != crc:
        scan.damage = "segment header checksum mismatch"
        return scan
    scan.prev_seq = prev_seq
    last, after_note = prev_seq, False
    pos = SEG_HEADER_BYTES
    view = memoryview(data)
    while pos < len(data):
        if len(data) - pos < REC_HEADER_BYTES:
            scan.damage = f"torn record header at byte {pos}"
            break
        n, crc, seq = _REC_HEAD.unpack_from(data, pos)
        is_note = bool(n & NOTE_BIT)
        length = n & ~NOTE_BIT
        if length > (MAX_NOTE_BYTES if is_note else max_record_bytes):
            scan.damage = f"record at byte {pos} claims {n} bytes (more than {max_record_bytes})"
            break
        end = pos + REC_HEADER_BYTES + length
        if end > len(data):
            scan.damage = f"torn record at byte {pos} ({len(data) - pos} of {REC_HEADER_BYTES + length} bytes)"
            break
        payload = view[pos + REC_HEADER_BYTES:end]
        if _crc(n, seq, payload) != crc:
            scan.damage = f"checksum mismatch in the record at byte {pos} (seq field {seq})"
            break
        if seq < last or (seq == last and not is_note and not after_note):
            scan.damage = f"record at byte {pos} has seq {seq}, not after {last}"
            break
        if is_note:
            try:
                scan.notes.append((seq, decode_note(bytes(payload))))
            except ValueError as exc:
                scan.damage = f"bad note at byte {pos}: {exc}"
                break
        else:
            scan.records.append((seq, bytes(payload)))
        last, after_note = seq, is_note
        pos = end
    scan.valid_bytes, scan.last_seq = pos, last
    return scan


@dataclass
class _Pending:
    """A record written and not known to be durable yet (``batch``): rewritten if its fsync fails."""

    index: int                    # its segment
    offset: int                   # where it starts in that segment
    seq: int
    parts: tuple[bytes, ...]      # its bytes (header, payload[, header, payload])


def _write_all(fd: int, parts: Sequence[bytes], size: int) -> None:
    """``os.writev`` of ``parts`` (``size`` bytes in all), continued after a short write."""
    views = [memoryview(p) for p in parts]
    done = os.writev(fd, views)
    while done < size:   # short (a signal, a nearly full disk): go on from where it stopped
        skip, rest = done, []
        for v in views:
            if skip >= len(v):
                skip -= len(v)
                continue
            rest.append(v[skip:])
            skip = 0
        n = os.writev(fd, rest)
        if n <= 0:   # nothing written and no error: never loop on it
            raise OSError(errno.EIO, f"writev wrote nothing of {size - done} bytes")
        done += n


class FrameLog:
    """Appender of one session's log (one writer: the session's worker, or a snapshot under the session lock).

    Args:
        directory: the session's log folder (created).
        fsync: ``always`` | ``batch`` | ``off`` (see the module doc).
        batch_ms: group-commit window of ``batch``: after an idle spell the committer waits this long for
            more records before its fsync (while an fsync runs, the records written meanwhile form the next
            batch, with no wait).
        segment_bytes: a segment is closed once it holds this many bytes.
        last_seq: seq of the last record already in the log (the new segment's ``prev_seq``).
        first_index: the lowest index a new segment may take (indexes never go back, even when every
            segment was deleted: snapshots name the segment index their coverage ends at).

    A failed fsync (``batch``) is never taken for durability: after an fsync error the kernel may have
    dropped the dirty pages and a later fsync of the same file can succeed without them (PostgreSQL's
    "fsyncgate"). So every record written since the last good fsync is rewritten (:meth:`_repair`): the
    segment holding the first of them is cut back to the record before it, later segments are deleted, and
    the records (kept in memory until durable) go to a new segment, fsynced. Until that succeeds the log is
    :attr:`broken`: appends raise :class:`LogWriteError` (UNAVAILABLE), callbacks get the error, and each
    :meth:`request_repair` tries again; ``on_repaired(seq)`` is called once the log is durable up to ``seq``.
    """

    def __init__(self, directory: Path, fsync: str = "batch", batch_ms: float = 2.0,
                 segment_bytes: int = 64 << 20, last_seq: int = -1, first_index: int = 0):
        if fsync not in FSYNC_MODES:
            raise ValueError(f"fsync must be one of {FSYNC_MODES}, got {fsync!r}")
        self.directory = Path(directory)
        self.mode = fsync
        self.batch_s = max(0.0, batch_ms) / 1e3
        self.segment_bytes = int(segment_bytes)
        self.last_seq = int(last_seq)
        self.durable_seq = int(last_seq)          # the last record known durable (``batch``)
        self.fsyncs = 0
        self.on_repaired: Callable[[int], None] | None = None
        segs = list_segments(self.directory)
        self._next_index = max(segs[-1][0] + 1 if segs else 0, int(first_index))
        self._fd: int | None = None
        self._index = -1
        self._size = 0
        self._io = threading.RLock()             # file operations: the writer's vs a repair's
        self._cond = threading.Condition()
        self._dirty: dict[int, bool] = {}        # fd -> close it after its fsync (a rotated segment)
        self._pending: list[_Pending] = []       # written, not known durable (in order)
        self._waiters: list[Durable] = []
        self._broken: LogWriteError | None = None
        self._repair_asked = False
        self._closing = False
        self._thread = None
        if self.mode == "batch":
            self._thread = threading.Thread(target=self._commit_loop, name="framelog-commit", daemon=True)
            self._thread.start()

    @property
    def durable(self) -> bool:
        """False under ``--fsync off``: acknowledged frames survive a process crash, not a power cut."""
        return self.mode != "off"

    @property
    def broken(self) -> LogWriteError | None:
        """The fsync error that stopped the log (None: it works): nothing is appended until a repair."""
        return self._broken

    @property
    def current_index(self) -> int:
        """Index of the segment the next record goes to (opened lazily)."""
        return self._index if self._fd is not None else self._next_index

    # -- writing -------------------------------------------------------------------------------
    def _open_segment(self, prev_seq: int | None = None) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        index = self._next_index
        path = self.directory / f"{index:08d}.seg"
        faults.hit("log-write")
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        try:
            head = segment_header(self.last_seq if prev_seq is None else prev_seq)
            faults.hit("segment-open", lambda: os.write(fd, head[:len(head) // 2]))
            if os.write(fd, head) != len(head):
                raise OSError(errno.EIO, "short write of a segment header")
            if self.mode != "off":          # the header and the new directory entry are durable
                os.fsync(fd)
                _fsync_dir(self.directory)
        except BaseException:
            os.close(fd)
            path.unlink(missing_ok=True)
            raise
        self._fd, self._index, self._size = fd, index, len(head)
        self._next_index = index + 1

    def append(self, seq: int, payload: bytes, note: dict | None = None) -> None:
        """Write one frame record, after a ``note`` (:func:`encode_note`) at the same seq when given, as one
        write: both or neither (raises :class:`LogWriteError`, leaving the log valid). Durable once a
        :meth:`when_durable` callback registered after it has been called with no error."""
        seq = int(seq)
        if seq <= self.last_seq:
            raise ValueError(f"seq {seq} is not after the log's last seq {self.last_seq}")
        n = len(payload)
        parts: tuple[bytes, ...] = (_REC_HEAD.pack(n, _crc(n, seq, payload), seq), payload)
        if note is not None:
            body = encode_note(note)
            m = len(body) | NOTE_BIT
            parts = (_REC_HEAD.pack(m, _crc(m, seq, body), seq), body) + parts
        self._write(seq, parts, f"frame {seq}")
        faults.hit("append")

    def append_note(self, seq: int, counts: dict) -> None:
        """Write a note (:func:`encode_note`) at ``seq`` (at or after the log's last seq); raises
        :class:`LogWriteError` like :meth:`append`."""
        seq = int(seq)
        if seq < self.last_seq:
            raise ValueError(f"note seq {seq} is before the log's last seq {self.last_seq}")
        body = encode_note(counts)
        m = len(body) | NOTE_BIT
        self._write(seq, (_REC_HEAD.pack(m, _crc(m, seq, body), seq), body), f"a note at seq {seq}")

    def _write(self, seq: int, parts: tuple[bytes, ...], what: str) -> None:
        with self._io:
            if self._broken is not None:
                raise LogWriteError(self._broken, f"cannot append {what}: the log is stopped since an fsync "
                                    f"failed (durable up to seq {self.durable_seq})")
            length = sum(len(p) for p in parts)
            try:
                if self._fd is None or (self._size > SEG_HEADER_BYTES and self._size + length > self.segment_bytes):
                    self.rotate()
                    self._open_segment()
            except OSError as exc:
                raise LogWriteError(exc, "cannot open a log segment") from exc
            start = self._size
            try:
                faults.hit("log-write")
                faults.hit("append-torn", lambda: os.write(self._fd, b"".join(parts)[:length // 2]))
                _write_all(self._fd, parts, length)
                if self.mode == "always":
                    faults.hit("fsync")
                    os.fdatasync(self._fd)      # the records and the file size; not the timestamps
                    self.fsyncs += 1
            except OSError as exc:
                try:
                    os.ftruncate(self._fd, start)   # drop the partial record: the segment ends on a whole one
                except OSError:
                    log.exception("cannot cut log segment %d back to %d bytes", self._index, start)
                raise LogWriteError(exc, f"cannot append {what} to the log") from exc
            self._size = start + length
            self.last_seq = seq
            if self.mode == "batch":
                with self._cond:
                    self._pending.append(_Pending(self._index, start, seq, parts))
                    self._dirty.setdefault(self._fd, False)
            else:
                self.durable_seq = seq

    def when_durable(self, callback: Durable) -> None:
        """Call ``callback(error)`` once every record appended so far is durable (``error`` None), or with
        the fsync error when they may not be (in registration order)."""
        if self.mode != "batch":
            callback(None)
            return
        with self._cond:
            if self._closing and self._thread is None:
                callback(self._broken)
                return
            self._waiters.append(callback)
            self._cond.notify()

    def request_repair(self) -> None:
        """A broken log: try the rewrite again (in the committer thread; ``on_repaired`` says when it worked)."""
        with self._cond:
            if self._broken is not None:
                self._repair_asked = True
                self._cond.notify()

    def rotate(self) -> int:
        """Close the current segment; the next record opens a new one. Returns that next segment's index:
        every record written so far is in a segment below it."""
        with self._io:
            if self._fd is not None:
                fd, self._fd, self._index = self._fd, None, -1
                if self.mode == "batch":
                    with self._cond:
                        self._dirty[fd] = True        # the committer fsyncs, then closes it
                        self._cond.notify()
                else:
                    os.close(fd)                       # 'always': already fsynced; 'off': never
            return self._next_index

    def delete_segments_below(self, index: int) -> int:
        """Delete the segments whose index is below ``index`` (covered by a durable snapshot), oldest first
        (a crash in between leaves a log that still starts before the snapshot); returns how many."""
        n = 0
        with self._io:
            for i, path in list_segments(self.directory):
                if i < index and i != self._index:
                    path.unlink(missing_ok=True)
                    n += 1
                    faults.hit("prune")
        return n

    def close(self) -> None:
        """Make everything durable (batch), stop the committer, close the segment."""
        self.rotate()
        with self._cond:
            self._closing = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(30)
            self._thread = None

    # -- group commit --------------------------------------------------------------------------
    def _commit_loop(self) -> None:
        """One fsync per batch. The worker never waits for it: it goes on writing records while an fsync
        runs, and those records (and the callbacks registered after them) make the next batch, fsynced as
        soon as this one is done. The ``batch_s`` wait applies only to the first record after an idle spell."""
        idle = True
        while True:
            with self._cond:
                while not (self._waiters or self._dirty or self._closing or self._repair_asked):
                    idle = True
                    self._cond.wait()
                if self._closing and not self._waiters and (not self._dirty or self._broken is not None):
                    break
            if idle and self.batch_s and not self._closing and self._broken is None:
                time.sleep(self.batch_s)           # the frames of the next few ms share this fsync
            idle = False
            with self._cond:
                waiters, self._waiters = self._waiters, []
                dirty, self._dirty = self._dirty, {}
                pending, self._pending = self._pending, []
                asked, self._repair_asked = self._repair_asked, False
            error: OSError | None = self._broken
            if error is None:
                for fd in dirty:
                    try:
                        faults.hit("fsync")
                        os.fdatasync(fd)        # the records and the file size; not the timestamps
                        self.fsyncs += 1
                    except OSError as exc:
                        error = exc
                        break
            repaired = False
            if error is None:
                for fd, close_after in dirty.items():
                    if close_after:
                        os.close(fd)
                if pending:
                    self.durable_seq = pending[-1].seq
            else:
                with self._cond:                   # not durable: the records and files go back for the repair
                    self._pending[:0] = pending
                    self._dirty = {**dirty, **self._dirty}
                if self._broken is None:
                    log.error("frame log fsync failed in %s: %s; rewriting the records written since the last "
                              "good fsync (seq %d on)", self.directory, error, self.durable_seq + 1)
                    self._broken = LogWriteError(error, "the frame log's fsync failed")
                    asked = True
                if asked:
                    repaired = self._repair()
                    error = None if repaired else self._broken
            for cb in waiters:
                try:
                    cb(error)
                except Exception:  # noqa: BLE001
                    log.exception("durability callback failed")
            if repaired and self.on_repaired is not None:
                try:
                    self.on_repaired(self.durable_seq)
                except Exception:  # noqa: BLE001
                    log.exception("repair callback failed")
        for fd in self._dirty:                     # closing a broken log: its files as they are
            _close_quietly(fd)
        self._dirty = {}

    def _repair(self) -> bool:
        """Rewrite every record not known durable into a new segment (see the class doc); True once they
        are durable. Runs in the committer thread; the writer waits (``_io``)."""
        with self._io:
            with self._cond:
                recs = list(self._pending)
                dirty, self._dirty = self._dirty, {}
            for fd in set(dirty) | ({self._fd} if self._fd is not None else set()):
                _close_quietly(fd)          # the current segment too: the next records go after the rewrite
            self._fd, self._index = None, -1
            new: Path | None = None
            try:
                if recs:
                    first = recs[0]
                    for i, path in list_segments(self.directory):
                        if i > first.index:          # written after the first suspect record: only suspect ones
                            path.unlink(missing_ok=True)
                    old = self.directory / f"{first.index:08d}.seg"
                    if old.exists() and not old.is_symlink():
                        with open(old, "r+b") as f:
                            f.truncate(first.offset)
                            faults.hit("fsync")
                            os.fsync(f.fileno())
                    _fsync_dir(self.directory)
                    self._open_segment(prev_seq=self.durable_seq)
                    new = self.directory / f"{self._index:08d}.seg"
                    moved = []
                    for rec in recs:
                        length = sum(len(p) for p in rec.parts)
                        _write_all(self._fd, rec.parts, length)
                        moved.append(_Pending(self._index, self._size, rec.seq, rec.parts))
                        self._size += length
                    faults.hit("fsync")
                    os.fdatasync(self._fd)
                    self.fsyncs += 1
            except OSError as exc:
                if self._fd is not None:
                    _close_quietly(self._fd)
                    self._fd, self._index = None, -1
                if new is not None:
                    new.unlink(missing_ok=True)
                log.error("frame log %s: the rewrite after a failed fsync failed too (%s); frames are refused "
                          "until it works (durable up to seq %d)", self.directory, exc, self.durable_seq)
                self._broken = LogWriteError(exc, "the frame log's fsync failed and its rewrite too")
                return False
            with self._cond:
                self._pending = []
            if recs:
                self.durable_seq = recs[-1].seq
                log.warning("frame log %s: %d record(s) after the failed fsync rewritten to segment %d; "
                            "durable up to seq %d", self.directory, len(recs), self._index, self.durable_seq)
            self._broken = None
            return True


def _close_quietly(fd: int) -> None:
    try:
        os.close(fd)
    except OSError:
        pass


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@dataclass
class Replay:
    """What :func:`read_log` kept and dropped."""

    records: list[tuple[int, bytes]] = field(default_factory=list)   # (seq, payload) after ``after_seq``
    notes: list[tuple[int, dict]] = field(default_factory=list)      # (seq, counts) after ``after_seq``
    last_seq: int = -1               # the last seq the log holds (records at or below after_seq included)
    dropped: list[str] = field(default_factory=list)                  # what was cut, in words
    dropped_bytes: int = 0
    ok: bool = True                  # False: the log does not reach back to after_seq (gap)


class UnprovenLog(OSError):
    """Recovery could not make a segment durable (its fsync failed): its records may exist only in the page
    cache, so they are not replayed, and nothing of the log is changed (a later start tries again)."""


def settle_segment(path: Path) -> None:
    """Make what the page cache holds of a segment durable, then drop its cached pages, so that the next
    read comes from the disk. After a failed fsync the kernel may have marked pages clean that the disk
    never got (PostgreSQL's "fsyncgate"); a process that restarts would read them from the cache and replay
    records never proven on disk. Read back from the disk instead, such records fail their checksum and are
    cut like a torn tail. Raises :class:`UnprovenLog` when the fsync fails (the disk still fails)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        try:
            faults.hit("recovery-fsync")
            os.fsync(fd)
        except OSError as exc:
            raise UnprovenLog(exc.errno, f"segment {path.name}: fsync failed at recovery ({exc.strerror or exc}): "
                              "its records cannot be proven on disk; the log is left as it is until the disk "
                              "works") from exc
        if hasattr(os, "posix_fadvise"):   # Linux and most POSIX systems; elsewhere the cache is read
            try:
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            except OSError:
                pass
    finally:
        os.close(fd)


def read_log(directory: Path, after_seq: int, max_record_bytes: int, repair: bool = True) -> Replay:
    """Every valid record after ``after_seq``, in order, checking the segment chain.

    Stops at the first damage (torn / corrupt record, bad header, missing segment): with ``repair``
    the damaged segment is cut back to its last valid record and the segments after it are deleted,
    so new records continue a clean log. What was cut is listed in ``Replay.dropped``.

    With ``repair`` (a server's recovery) every segment is first made durable and read back from the disk
    (:func:`settle_segment`): a record counts only once it is proven on disk. If a segment cannot be
    fsynced, :class:`UnprovenLog` is raised before any file is changed.
    """
    out = Replay(last_seq=after_seq)
    prev_last: int | None = None          # last seq of the previous segment read
    segs = list_segments(directory)
    if repair:
        for _, path in segs:
            settle_segment(path)
    for k, (index, path) in enumerate(segs):
        scan = scan_segment(path, max_record_bytes)
        broken = ""
        if scan.prev_seq is None:
            broken = f"segment {path.name}: {scan.damage}"
        elif prev_last is None and scan.prev_seq > after_seq:
            broken = (f"segment {path.name} starts after seq {scan.prev_seq}, the snapshot ends at {after_seq}: "
                      "the segments between are missing")
            out.ok = False
        elif prev_last is not None and scan.prev_seq != prev_last:
            broken = f"segment {path.name} follows seq {scan.prev_seq}, the segment before ends at {prev_last} " \
                     "(a segment is missing)"
        if broken:
            _drop(out, segs[k:], broken, repair)
            return out
        out.records += [(seq, payload) for seq, payload in scan.records if seq > after_seq]
        out.notes += [(seq, counts) for seq, counts in scan.notes if seq > after_seq]
        out.last_seq = max(out.last_seq, scan.last_seq)
        prev_last = scan.last_seq
        if scan.damage:
            lost = scan.size - scan.valid_bytes
            msg = f"segment {path.name}: {scan.damage}; cut {lost} byte(s)"
            out.dropped.append(msg)
            out.dropped_bytes += lost
            if repair:
                with open(path, "r+b") as f:
                    f.truncate(scan.valid_bytes)
                    f.flush()
                    os.fsync(f.fileno())
            _drop(out, segs[k + 1:], f"after the damage in {path.name}", repair)
            return out
    return out


def _drop(out: Replay, segs: list[tuple[int, Path]], why: str, repair: bool) -> None:
    for _, path in segs:
        size = path.stat().st_size
        out.dropped.append(f"{why}: dropped segment {path.name} ({size} bytes)")
        out.dropped_bytes += size
        if repair:
            path.unlink(missing_ok=True)
