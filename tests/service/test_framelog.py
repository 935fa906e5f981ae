"""The frame log alone: records round-trip in every fsync mode; torn tails, bit flips and missing segments
are found at recovery, cut, and reported, keeping every valid record before the damage."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest
from embodiedsplat_server.framelog import (
    REC_HEADER_BYTES, SEG_HEADER_BYTES, FrameLog, LogWriteError, encode_record, list_segments, read_log, scan_segment,
)

MAX = 1 << 20


def _payloads(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.bytes(int(rng.integers(0, 3000))) for _ in range(n)]


def _write(directory, payloads, mode="batch", seqs=None, segment_bytes=64 << 20):
    fl = FrameLog(directory, fsync=mode, batch_ms=1.0, segment_bytes=segment_bytes)
    done = []
    seqs = seqs or list(range(len(payloads)))
    for seq, p in zip(seqs, payloads, strict=True):
        fl.append(seq, p)
        fl.when_durable(lambda err, seq=seq: done.append((seq, err)))
    fl.close()
    return done


@pytest.mark.parametrize("mode", ["always", "batch", "off"])
def test_records_round_trip_in_order(tmp_path, mode):
    payloads = _payloads(50)
    seqs = sorted(np.random.default_rng(1).choice(10_000, 50, replace=False).tolist())   # gaps are fine
    done = _write(tmp_path, payloads, mode, seqs, segment_bytes=20_000)
    assert done == [(s, None) for s in seqs]            # every callback, in order, no error
    assert len(list_segments(tmp_path)) > 2             # rotated at the size limit
    replay = read_log(tmp_path, -1, MAX)
    assert replay.dropped == [] and replay.ok
    assert replay.records == list(zip(seqs, payloads, strict=True))
    after = read_log(tmp_path, seqs[20], MAX)           # replay after a snapshot at seqs[20]
    assert [s for s, _ in after.records] == seqs[21:]


def test_short_writes_are_continued(tmp_path, monkeypatch):
    """A record goes out as one writev of its header and payload (with a note before it); a writev that
    writes less (a signal, a nearly full disk) is continued where it stopped: the records read back whole."""
    real = os.writev
    calls = []

    def short_writev(fd, buffers):   # at most 1000 bytes per call
        calls.append(len(buffers))
        out, left = [], 1000
        for b in buffers:
            out.append(bytes(b[:left]))
            left -= len(out[-1])
        return real(fd, out)

    monkeypatch.setattr(os, "writev", short_writev)
    payloads = _payloads(10, seed=3) + [bytes(range(256)) * 40]
    fl = FrameLog(tmp_path, fsync="off")
    for seq, p in enumerate(payloads):
        fl.append(seq, p, note={"rejected": 1, "last_error": "x"} if seq == 4 else None)
    fl.close()
    assert max(calls) >= 2 and len(calls) > len(payloads)       # header + payload together, and continued
    replay = read_log(tmp_path, -1, MAX)
    assert replay.dropped == [] and replay.records == list(enumerate(payloads))
    assert [seq for seq, _ in replay.notes] == [4]


def test_group_commit_shares_fsyncs(tmp_path):
    fl = FrameLog(tmp_path, fsync="batch", batch_ms=20.0)
    got = threading.Event()
    for seq in range(200):
        fl.append(seq, b"x" * 100)
    fl.when_durable(lambda err: got.set())
    assert got.wait(10)
    fl.close()
    assert 1 <= fl.fsyncs < 10


def test_torn_tail_is_cut_and_reported(tmp_path):
    payloads = _payloads(20)
    _write(tmp_path, payloads)
    (_, seg), = list_segments(tmp_path)
    size = seg.stat().st_size
    os.truncate(seg, size - 7)                          # the last record is torn
    replay = read_log(tmp_path, -1, MAX)
    assert [p for _, p in replay.records] == payloads[:19]
    assert replay.last_seq == 18 and len(replay.dropped) == 1 and "torn" in replay.dropped[0]
    assert seg.stat().st_size == size - REC_HEADER_BYTES - len(payloads[19])   # cut back to a whole record
    again = read_log(tmp_path, -1, MAX)                 # repaired: clean now
    assert again.dropped == [] and len(again.records) == 19
    fl = FrameLog(tmp_path, fsync="always", last_seq=again.last_seq)   # and it goes on
    fl.append(19, b"new")
    fl.close()
    assert read_log(tmp_path, -1, MAX).records[-1] == (19, b"new")


def test_bit_flip_keeps_the_records_before_it(tmp_path):
    payloads = _payloads(30)
    _write(tmp_path, payloads, segment_bytes=15_000)
    segs = list_segments(tmp_path)
    assert len(segs) >= 3
    in_seg0 = len(scan_segment(segs[0][1], MAX).records)
    seg = segs[1][1]
    data = bytearray(seg.read_bytes())
    n0 = int.from_bytes(data[SEG_HEADER_BYTES:SEG_HEADER_BYTES + 4], "little")
    data[SEG_HEADER_BYTES + REC_HEADER_BYTES + n0 + REC_HEADER_BYTES + 1] ^= 0x10   # 2nd record of segment 1
    seg.write_bytes(bytes(data))
    replay = read_log(tmp_path, -1, MAX)
    assert [p for _, p in replay.records] == payloads[:in_seg0 + 1]   # all before the damage, nothing after
    assert "checksum" in replay.dropped[0]
    assert any("dropped segment" in d for d in replay.dropped)         # later segments would leave a gap
    assert [i for i, _ in list_segments(tmp_path)] == [segs[0][0], segs[1][0]]


def test_missing_segment_is_a_broken_chain(tmp_path):
    payloads = _payloads(30)
    _write(tmp_path, payloads, segment_bytes=15_000)
    segs = list_segments(tmp_path)
    in_seg0 = len(scan_segment(segs[0][1], MAX).records)
    segs[1][1].unlink()
    replay = read_log(tmp_path, -1, MAX)
    assert [p for _, p in replay.records] == payloads[:in_seg0]
    assert any("missing" in d for d in replay.dropped)
    # segments a snapshot covers may be gone: a replay after it needs none of them
    _write(tmp_path / "b", payloads, segment_bytes=15_000)
    segs = list_segments(tmp_path / "b")
    covered = len(scan_segment(segs[0][1], MAX).records) + len(scan_segment(segs[1][1], MAX).records)
    for _, p in segs[:2]:
        p.unlink()
    after = read_log(tmp_path / "b", covered - 1, MAX)
    assert after.dropped == [] and [p for _, p in after.records] == payloads[covered:]
    gap = read_log(tmp_path / "b", covered - 2, MAX, repair=False)       # one record short: a gap
    assert not gap.ok and gap.records == []


def test_append_failure_leaves_a_valid_log(tmp_path):
    fl = FrameLog(tmp_path, fsync="always")
    fl.append(0, b"a" * 100)
    os.close(fl._fd)                                     # the next write fails (EBADF: an I/O error)
    fd = os.open(os.devnull, os.O_RDONLY)
    fl._fd = fd
    with pytest.raises(LogWriteError) as e:
        fl.append(1, b"b" * 100)
    assert e.value.status == "UNAVAILABLE"
    assert fl.last_seq == 0


def test_symlinked_segments_are_not_read_or_repaired(tmp_path):
    outside = tmp_path / "outside.bin"
    outside.write_bytes(b"precious" * 100)
    (tmp_path / "log").mkdir()
    _write(tmp_path / "log", _payloads(3))
    (tmp_path / "log" / "00000007.seg").symlink_to(outside)
    replay = read_log(tmp_path / "log", -1, MAX)
    assert len(replay.records) == 3 and replay.dropped == []
    assert outside.read_bytes() == b"precious" * 100


def test_notes_round_trip_across_segments_and_a_torn_note_is_cut(tmp_path):
    """Notes (counts of frames refused without a record) at a refused frame's own seq, and just before the
    next frame record at that frame's seq; they chain segments like frames; a torn note is damage."""
    fl = FrameLog(tmp_path, fsync="always", segment_bytes=600)
    fl.append(0, b"a" * 200)
    fl.append_note(1, {"rejected": 1, "last_error": "seq 1: bad pose"})      # refused for good at seq 1
    fl.append(2, b"b" * 200, note={"rejected": 3, "last_error": "disk"})    # 3 refused, then frame 2
    with pytest.raises(ValueError):
        fl.append(2, b"again")                                              # a frame never repeats a seq
    fl.append_note(2, {"rejected": 1, "last_error": ""})                    # ...a note may
    fl.append(5, b"c" * 200)
    fl.close()
    assert len(list_segments(tmp_path)) >= 2
    replay = read_log(tmp_path, -1, MAX)
    assert replay.dropped == [] and replay.last_seq == 5
    assert [s for s, _ in replay.records] == [0, 2, 5]
    assert replay.notes == [(1, {"rejected": 1, "last_error": "seq 1: bad pose"}),
                            (2, {"rejected": 3, "last_error": "disk"}), (2, {"rejected": 1, "last_error": ""})]
    assert [n for _, n in read_log(tmp_path, 1, MAX).notes] == [{"rejected": 3, "last_error": "disk"},
                                                                 {"rejected": 1, "last_error": ""}]
    # a torn note, then (once cut) a crafted note whose payload is not one: recovery stops before each
    fl = FrameLog(tmp_path, fsync="off", last_seq=5)
    fl.append_note(6, {"rejected": 2, "last_error": ""})
    fl.close()
    seg = list_segments(tmp_path)[-1][1]
    os.truncate(seg, seg.stat().st_size - 3)
    replay = read_log(tmp_path, -1, MAX)
    assert replay.last_seq == 5 and "torn" in replay.dropped[0] and len(replay.notes) == 3
    with open(seg, "ab") as f:
        f.write(encode_record(7, b'{"rejected": -4}', note=True))
    replay = read_log(tmp_path, -1, MAX)
    assert replay.last_seq == 5 and "bad note" in replay.dropped[0] and len(replay.notes) == 3


def _failing_fdatasync(monkeypatch, fail_calls):
    """os.fdatasync failing with EIO on the given calls (1-based), as a disk that fails and comes back."""
    import errno

    from embodiedsplat_server import framelog

    real, calls = framelog.os.fdatasync, [0]

    def fdatasync(fd):
        calls[0] += 1
        if calls[0] in fail_calls:
            raise OSError(errno.EIO, "Input/output error")
        real(fd)

    monkeypatch.setattr(framelog.os, "fdatasync", fdatasync)
    return calls


def test_a_failed_fsync_is_never_durable_and_the_records_are_rewritten(tmp_path, monkeypatch):
    """fsyncgate: after an fsync error the records since the last good fsync are rewritten to a new segment
    (the old one cut back), so the log holds each record once, in order, and every callback says durable."""
    calls = _failing_fdatasync(monkeypatch, {2})          # the second batch's fsync fails, the rewrite works
    fl = FrameLog(tmp_path, fsync="batch", batch_ms=0.0)
    repaired, done = [], []
    fl.on_repaired = repaired.append
    payloads = _payloads(30, seed=3)
    for seq, p in enumerate(payloads):
        fl.append(seq, p)
        ev = threading.Event()
        fl.when_durable(lambda err, seq=seq, ev=ev: (done.append((seq, err)), ev.set()))
        assert ev.wait(10)                                   # one batch per record: the 2nd fails
    fl.close()
    assert calls[0] >= 3 and done == [(s, None) for s in range(30)] and repaired == [1]
    replay = read_log(tmp_path, -1, MAX, repair=False)
    assert replay.dropped == [] and replay.records == list(enumerate(payloads))
    assert len(list_segments(tmp_path)) == 2                 # cut back after record 0, the rest rewritten


def test_a_failed_fsync_whose_rewrite_fails_stops_the_log_until_repaired(tmp_path, monkeypatch):
    _failing_fdatasync(monkeypatch, {2, 3})                   # the fsync and the rewrite's fsync fail
    fl = FrameLog(tmp_path, fsync="batch", batch_ms=0.0)
    repaired = []
    fl.on_repaired = repaired.append
    errors = []
    for seq in range(3):
        fl.append(seq, b"frame %d" % seq)
        ev = threading.Event()
        fl.when_durable(lambda err, ev=ev: (errors.append(err), ev.set()))
        assert ev.wait(10)
        if fl.broken is not None:
            break
    assert errors[0] is None and isinstance(errors[1], OSError) and fl.broken is not None
    assert fl.durable_seq == 0                                # seq 1 is not durable
    with pytest.raises(LogWriteError, match="fsync") as info:
        fl.append(2, b"refused")
    assert info.value.status == "UNAVAILABLE"
    fl.request_repair()                                       # the disk works again
    deadline = threading.Event()
    for _ in range(200):
        if repaired:
            break
        deadline.wait(0.05)
    assert repaired == [1] and fl.broken is None and fl.durable_seq == 1
    fl.append(2, b"frame 2")
    fl.close()
    replay = read_log(tmp_path, -1, MAX, repair=False)
    assert replay.dropped == [] and replay.records == [(0, b"frame 0"), (1, b"frame 1"), (2, b"frame 2")]


def test_recovery_reads_each_segment_back_from_the_disk_after_making_it_durable(tmp_path, monkeypatch):
    """After a failed fsync the page cache may hold records the disk never got. Recovery fsyncs every segment
    and drops its cached pages before it reads it: what it replays is what the disk holds. Here the "disk"
    lost the last record (it becomes visible once the cache is dropped): it is cut and reported; a read
    of the cache alone (no repair) would have replayed it."""
    import embodiedsplat_server.framelog as framelog

    payloads = _payloads(6)
    _write(tmp_path, payloads, "batch")
    (_, seg), = list_segments(tmp_path)
    size = seg.stat().st_size
    last = REC_HEADER_BYTES + len(payloads[-1])
    assert len(read_log(tmp_path, -1, MAX, repair=False).records) == 6   # the cache's view
    synced, evicted = [], []
    real_fsync = os.fsync

    def fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}") if os.path.exists("/proc/self/fd") else fd)
        real_fsync(fd)

    def fadvise(fd, offset, length, advice):
        assert advice == os.POSIX_FADV_DONTNEED and (offset, length) == (0, 0)
        evicted.append(fd)
        with open(seg, "r+b") as f:                    # the disk's copy of the last record: zeros
            f.seek(size - last)
            f.write(bytes(last))

    monkeypatch.setattr(framelog.os, "fsync", fsync)
    monkeypatch.setattr(framelog.os, "posix_fadvise", fadvise, raising=False)
    replay = read_log(tmp_path, -1, MAX, repair=True)
    assert len(synced) >= 1 and len(evicted) == 1
    assert [s for s, _ in replay.records] == list(range(5))
    assert len(replay.dropped) == 1 and "checksum mismatch" in replay.dropped[0]
    assert seg.stat().st_size == size - last               # cut back to the last record proven on disk


def test_a_segment_that_cannot_be_fsynced_at_recovery_is_not_replayed_nor_changed(tmp_path, monkeypatch):
    import embodiedsplat_server.framelog as framelog

    _write(tmp_path, _payloads(4), "batch")
    (_, seg), = list_segments(tmp_path)
    before = seg.read_bytes() + b"torn"                 # a torn tail that a repair would cut
    seg.write_bytes(before)

    def fsync(fd):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(framelog.os, "fsync", fsync)
    with pytest.raises(framelog.UnprovenLog, match="fsync failed at recovery.*cannot be proven on disk"):
        read_log(tmp_path, -1, MAX, repair=True)
    assert seg.read_bytes() == before                   # nothing cut, nothing deleted: a later start retries
