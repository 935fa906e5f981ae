"""The fault suite: a server subprocess, the real client CLI (``embodiedsplat-client stream --resume``) and a
synthetic scene. The server is killed with SIGKILL at 15 points (between frames, mid-stream, while
snapshots are written, during restore, raced against timing; and at exact points through the
``EMBODIEDSPLAT_FAULT`` hook: mid-record, before an fsync, after a record and before its ack, while a
segment is opened, while a snapshot is renamed or the log pruned, during replay) and restarted on the
same ports; the client reconnects and resumes. In every trial: every frame acknowledged before the kill
survives, none is applied twice (``frames_received`` counts each frame once), and the final map equals
an uninterrupted run's, bit for bit. Damaged logs and snapshots (torn tail, bit flips) are recovered up
to the damage, the damage is reported, and a resuming client fills in the rest. A read-only or failing
disk (injected EROFS / EIO) refuses frames with UNAVAILABLE and ingest resumes once it is back."""

from __future__ import annotations

import contextlib
import os
import resource
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from durability_helpers import make_scene, state_diff
from embodiedsplat.io.snapshot import load_snapshot
from embodiedsplat_server.framelog import REC_HEADER_BYTES, SEG_HEADER_BYTES, list_segments, scan_segment

N = 40
SID = "robot-1"
ROOT = Path(__file__).resolve().parents[2]
# One kernel cache for every server start of the suite (a server otherwise caches under its own, fresh,
# data dir and compiles everything again); the suite's servers skip the warm-up, which they do not test.
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join(str(ROOT / p) for p in ("src", "server", "client/src")),
           EMBODIEDSPLAT_LOG_LEVEL="warning",
           NUMBA_CACHE_DIR=os.environ.get("NUMBA_CACHE_DIR") or str(ROOT / ".pytest_cache" / "numba"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``embodiedsplat-server`` in a subprocess on fixed ports (so a restart is the same address)."""

    def __init__(self, data_dir: Path, *flags: str):
        self.data_dir, self.flags = data_dir, flags
        self.grpc_port, self.http_port = _free_port(), _free_port()
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def start(self, wait: bool = True, max_file_bytes: int | None = None, fault: str = "") -> Server:
        cmd = [sys.executable, "-m", "embodiedsplat_server", "--grpc-host", "127.0.0.1", "--grpc-port",
               str(self.grpc_port), "--http-host", "127.0.0.1", "--http-port", str(self.http_port), "--data-dir",
               str(self.data_dir), "--perception", "supplied", "--no-snapshot-on-shutdown", "--no-warm-up", *self.flags]
        limit = None
        if max_file_bytes is not None:     # a disk that is "full" for files above this size (EFBIG)
            def limit():
                resource.setrlimit(resource.RLIMIT_FSIZE, (max_file_bytes, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
        env = dict(ENV, EMBODIEDSPLAT_FAULT=fault) if fault else ENV    # read by the server process only
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, text=True,
                                     preexec_fn=limit)
        if wait:
            self.wait_ready()
        return self

    def wait_ready(self) -> None:
        deadline = time.time() + 120
        line = ""
        while "grpc port" not in line:
            assert time.time() < deadline, "server did not start"
            line = self.proc.stdout.readline()
            assert line or self.proc.poll() is None, "server exited early"

    def wait_dead(self, acked: list[int], timeout: float = 90.0, snapshot_every_s: float | None = None) -> int:
        """Wait for the server to die (it kills itself at its fault point), polling ``last_seq`` meanwhile;
        returns the highest seen (a frame the server had acknowledged, or was about to). ``snapshot_every_s``:
        also ask for a snapshot that often (REST), so that a snapshot / pruning fault point is reached however
        fast the stream ends (the background snapshots only run while frames arrive)."""
        deadline = time.time() + timeout
        next_snapshot = time.time() + (snapshot_every_s or 0)
        while self.proc.poll() is None:
            assert time.time() < deadline, "the fault point was never reached"
            acked.append(_last_seq(self))
            if snapshot_every_s is not None and time.time() >= next_snapshot:
                with contextlib.suppress(httpx.HTTPError):   # the server may die answering it
                    httpx.post(f"{self.url}/v1/sessions/{SID}/snapshot", timeout=10)
                next_snapshot = time.time() + snapshot_every_s
            time.sleep(0.005)
        assert self.proc.returncode == -signal.SIGKILL
        return max(acked, default=-1)

    def kill9(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()

    def get(self, path: str) -> dict:
        return httpx.get(self.url + path, timeout=30).raise_for_status().json()

    def info(self) -> dict:
        return self.get(f"/v1/sessions/{SID}")

    def map_state(self) -> dict:
        snap = httpx.post(f"{self.url}/v1/sessions/{SID}/snapshot", timeout=60).raise_for_status().json()
        return load_snapshot(snap["path"])[0]

    def client(self, scene: Path, *args: str) -> subprocess.Popen:
        cmd = [sys.executable, "-m", "embodiedsplat_client.cli", "--grpc", f"127.0.0.1:{self.grpc_port}",
               "--http", self.url, "stream", str(scene), "--session", SID, "--resume", "--no-progress", *args]
        return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=ENV, text=True)

    def create_session(self) -> None:
        httpx.post(f"{self.url}/v1/sessions", json={"session_id": SID}, timeout=30).raise_for_status()


def _wait(pred, timeout=120.0, poll=0.005):
    deadline = time.time() + timeout
    while not pred():
        assert time.time() < deadline, "timed out"
        time.sleep(poll)


def _last_seq(server: Server) -> int:
    try:
        return server.info()["last_seq"]
    except httpx.HTTPError:
        return -2


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("scene") / "scene", N)


@pytest.fixture(scope="module")
def reference(scene, tmp_path_factory):
    """The map of an uninterrupted run (the same server, the same client)."""
    server = Server(tmp_path_factory.mktemp("ref")).start()
    try:
        server.create_session()
        cli = server.client(scene)
        assert cli.wait(120) == 0, cli.stderr.read()
        assert server.info()["last_seq"] == N - 1
        return server.map_state()
    finally:
        server.stop()


def _finish(server: Server, cli: subprocess.Popen, reference: dict, acked_before_kill: int,
            refused: bool = False) -> dict:
    assert cli.wait(180) == 0, cli.stderr.read()
    info = server.info()
    if not refused:   # restarted: every frame acknowledged before the kill was recovered
        assert info["recovery"]["last_seq"] >= acked_before_kill
    assert info["last_seq"] == N - 1 and (refused or info["frames_rejected"] == 0)
    # each frame counted once (recovered counters are exact); a refused frame was received twice
    assert info["frames_received"] == info["frames_processed"] == N + info["frames_rejected"]
    assert state_diff(reference, server.map_state()) == []       # 0 lost, 0 applied twice: the same map
    return info


@pytest.mark.parametrize("point", ["between-frames", "mid-stream-early", "mid-stream-late", "during-snapshot",
                                   "during-restore"])
def test_kill9_and_resume_loses_nothing(tmp_path, scene, reference, point):
    flags = ("--snapshot-every-keyframes", "1", "--snapshot-every-s", "0") if point == "during-snapshot" else ()
    server = Server(tmp_path, *flags, "--log-segment-mb", "0.2").start()
    try:
        server.create_session()
        if point == "between-frames":
            cli = server.client(scene, "--limit", "15")
            assert cli.wait(120) == 0, cli.stderr.read()
            acked = _last_seq(server)
            server.kill9()
            server.start()
            cli = server.client(scene)
        else:
            cli = server.client(scene)
            if point == "during-snapshot":
                sdir = tmp_path / "sessions" / SID
                _wait(lambda: _last_seq(server) >= 10)
                _wait(lambda: any(p.name.endswith(".tmp") for p in sdir.iterdir()), timeout=30, poll=0.0005)
            else:
                _wait(lambda: _last_seq(server) >= (5 if point == "mid-stream-early" else 25))
            acked = _last_seq(server)
            server.kill9()
            if point == "during-restore":
                server.start(wait=False)
                time.sleep(3.0)          # start-up and recovery under way
                server.kill9()
            server.start()
        _finish(server, cli, reference, acked)
    finally:
        server.stop()


# Exact crash points (EMBODIEDSPLAT_FAULT, server/embodiedsplat_server/faults.py): (rule, server flags, the
# recovered last_seq when the crash point fixes it exactly, a word the recovery report must hold). Counts
# start at 1: the n-th append is frame n - 1.
SNAPSHOTS = ("--snapshot-every-keyframes", "0", "--snapshot-every-s", "0.3")    # several during a stream
EXACT = {
    "mid-record": ("append-torn:13", (), 11, "torn"),                     # frame 12 half written
    "record-written-not-applied": ("append:21", (), 20, ""),             # frame 20 logged, never acked
    "applied-not-fsynced": ("applied:9", (), 8, ""),
    "durable-not-acked": ("acked:31", (), None, ""),
    "before-group-fsync": ("fsync:6", (), None, ""),
    "segment-header-torn": ("segment-open:4", ("--log-segment-mb", "0.05"), None, "segment header"),
    "snapshot-not-renamed": ("snapshot-write:2", SNAPSHOTS, None, ""),
    "snapshot-not-pruned": ("snapshot-durable:2", SNAPSHOTS, None, ""),
    "mid-log-pruning": ("prune:2", SNAPSHOTS + ("--log-segment-mb", "0.05"), None, ""),
    "mid-replay": ("acked:26", (), None, ""),                             # then killed again at replay:7
}


def _stream_in_chunks_until_dead(server: Server, scene: Path, step: int = 8) -> int:
    """Stream the scene ``step`` frames at a time with a REST snapshot after each chunk, until the server
    kills itself at its fault point; returns the highest ``last_seq`` seen. Each snapshot is at a new
    ``applied_seq``, so from the third on each one prunes: a pruning fault point is reached however fast the
    stream runs (snapshots repeated at one seq overwrite one file and prune nothing; CI once streamed all 40
    frames with too few background snapshots)."""
    acked = -1
    for limit in range(step, N + step, step):
        cli = server.client(scene, "--limit", str(min(limit, N)))
        while cli.poll() is None and server.proc.poll() is None:
            acked = max(acked, _last_seq(server))
            time.sleep(0.005)
        if server.proc.poll() is None:
            assert cli.wait(120) == 0, cli.stderr.read()
            acked = max(acked, _last_seq(server))
            with contextlib.suppress(httpx.HTTPError):   # the server may die answering it
                httpx.post(f"{server.url}/v1/sessions/{SID}/snapshot", timeout=30)
            with contextlib.suppress(subprocess.TimeoutExpired):
                server.proc.wait(1.0)
        if server.proc.poll() is not None:
            if cli.poll() is None:                       # it would retry for a server that is gone
                cli.kill()
                cli.wait(30)
            break
    assert server.proc.poll() is not None, "the fault point was never reached"
    assert server.proc.returncode == -signal.SIGKILL
    return acked


@pytest.mark.parametrize("point", list(EXACT))
def test_kill9_at_an_exact_point_loses_nothing(tmp_path, scene, reference, point):
    rule, flags, exact, word = EXACT[point]
    server = Server(tmp_path, *flags).start(fault=rule)
    try:
        server.create_session()
        if rule.startswith("prune"):
            acked = _stream_in_chunks_until_dead(server, scene)
            server.start()
            cli = server.client(scene)
        else:
            cli = server.client(scene)
            acked = server.wait_dead([], snapshot_every_s=0.3 if rule.startswith("snapshot") else None)
        if point == "mid-replay":      # recovery dies after 7 replayed frames: the log must be as it was
            server.start(wait=False, fault="replay:7")
            server.wait_dead([])
        if not rule.startswith("prune"):
            server.start()
        info = _finish(server, cli, reference, acked)
        rec = info["recovery"]
        if exact is not None:
            assert rec["last_seq"] == exact
        assert (word in " ".join(rec["dropped"])) if word else rec["dropped"] == [], rec
        if rule.startswith(("snapshot", "prune")):
            assert rec["snapshot"] is not None      # a snapshot was durable before the crash
            assert not list((tmp_path / "sessions" / SID).glob(".*.tmp"))   # the stale temp file is gone
    finally:
        server.stop()


def test_read_only_and_failing_disk_refuse_frames_and_ingest_resumes(tmp_path, scene, reference):
    """EROFS and EIO on every log write while a flag file exists (injected: root ignores permissions)."""
    import grpc
    from embodiedsplat_client import Client, iter_dataset, pb

    ro, eio = tmp_path / "read-only", tmp_path / "io-error"
    data = tmp_path / "data"
    server = Server(data, "--snapshot-every-s", "0", "--snapshot-every-keyframes", "0")
    server.start(fault=f"log-write:EROFS@{ro},log-write:EIO@{eio},snapshot-write:EROFS@{ro}")
    frames = list(iter_dataset(scene))
    try:
        server.create_session()
        with Client(f"127.0.0.1:{server.grpc_port}", server.url) as c:
            s = c.session(SID)
            assert not s.stream(frames[:10]).rejected
            before = server.map_state()                                     # snapshot at seq 9
            for flag, seqs, words in ((ro, range(10, 15), "Read-only file system"),
                                      (eio, range(15, 20), "Input/output error")):
                flag.touch()
                acks = s.stream(frames[seqs.start:seqs.stop]).acks
                assert [a.seq for a in acks] == list(seqs) and all(a.status == pb.FrameAck.STATUS_REJECTED for a in acks)
                assert {a.code for a in acks} == {grpc.StatusCode.UNAVAILABLE.value[0]}, acks[0]
                assert words in acks[0].error and "not applied" in acks[0].error
                info = server.info()
                assert info["state"] == "open" and info["last_seq"] == seqs.start - 1
                if flag is ro:      # a snapshot cannot be written either: 503, the previous one stays
                    r = httpx.post(f"{server.url}/v1/sessions/{SID}/snapshot", timeout=60)
                    assert r.status_code == 503 and "Read-only" in r.text, r.text
                    assert state_diff(before, load_snapshot(
                        data / "sessions" / SID / f"snap-{10:020d}.snap")[0]) == []
                flag.unlink()                                            # writable again: the same frames
                assert not s.stream(frames[seqs.start:seqs.stop]).rejected
        log_dir = data / "sessions" / SID / "log"
        from embodiedsplat_server.framelog import read_log

        assert read_log(log_dir, -1, 1 << 30, repair=False).dropped == []          # whole records only
        _finish(server, server.client(scene), reference, 19, refused=True)
        info = server.info()
        assert info["frames_rejected"] == 10
        server.kill9()
        # the newest snapshot (taken by _finish) lost: the one at seq 9 and the log after it, whose notes
        # count the 10 refused frames, give the same counters
        newest = data / "sessions" / SID / f"snap-{N:020d}.snap"
        raw = bytearray(newest.read_bytes())
        raw[-100] ^= 0x10
        newest.write_bytes(bytes(raw))
        server.start()
        again = server.info()
        assert again["recovery"]["snapshot"] == f"snap-{10:020d}.snap" and again["recovery"]["replayed"] == 30
        assert {k: again[k] for k in ("frames_received", "frames_rejected", "frames_processed", "last_seq")} == \
            {k: info[k] for k in ("frames_received", "frames_rejected", "frames_processed", "last_seq")}
    finally:
        server.stop()


def test_failed_fsync_is_not_durable_and_the_log_is_rewritten_when_the_disk_is_back(tmp_path, scene, reference):
    """EIO on the log's fsync (--fsync batch; injected while a flag file exists). After an fsync error the
    page cache may hold pages the disk never got (PostgreSQL's fsyncgate), so the frame must not count as
    durable: it is answered UNAVAILABLE, last_seq stays before it, later frames are refused; once the disk
    works the log is rewritten, the client resumes, and the map equals an uninterrupted run's (also after
    a kill -9)."""
    import grpc
    from embodiedsplat_client import Client, iter_dataset

    eio = tmp_path / "io-error"
    data = tmp_path / "data"
    server = Server(data, "--snapshot-every-s", "0", "--snapshot-every-keyframes", "0", "--fsync", "batch")
    server.start(fault=f"fsync:EIO@{eio}")
    frames = list(iter_dataset(scene))
    try:
        server.create_session()
        with Client(f"127.0.0.1:{server.grpc_port}", server.url) as c:
            s = c.session(SID)
            assert not s.stream(frames[:10]).rejected
            eio.touch()
            with pytest.raises(grpc.RpcError) as failed:        # applied, its fsync failed: not acknowledged
                s.add_frame(frames[10])
            assert failed.value.code() == grpc.StatusCode.UNAVAILABLE
            assert "fsync failed" in failed.value.details() and "not durable" in failed.value.details()
            info = server.info()
            assert info["last_seq"] == 9 and info["queue_depth"] == 0 and info["state"] == "open"
            assert "fsync failed" in info["last_error"]
            with pytest.raises(grpc.RpcError) as refused:       # the log is stopped: refused up front
                s.add_frame(frames[11])
            assert refused.value.code() == grpc.StatusCode.UNAVAILABLE and "refused" in refused.value.details()
            assert server.info()["last_seq"] == 9 and server.info()["frames_received"] == 11
        eio.unlink()                                            # the disk works again: the next frame repairs
        info = _finish(server, server.client(scene), reference, 9, refused=True)
        assert info["frames_rejected"] == 0 and info["frames_received"] == N   # each frame counted once
        log_dir = data / "sessions" / SID / "log"
        from embodiedsplat_server.framelog import read_log

        replay = read_log(log_dir, -1, 1 << 30, repair=False)   # each frame once, in order, nothing torn
        assert replay.dropped == [] and [q for q, _ in replay.records] == list(range(N))
        info = server.info()
        server.kill9()
        for snap in (data / "sessions" / SID).glob("snap-*.snap"):   # recovery from the rewritten log alone
            snap.unlink()
        server.start()
        again = server.info()
        assert again["recovery"]["dropped"] == [] and again["recovery"]["replayed"] == N
        assert {k: again[k] for k in ("frames_received", "frames_processed", "last_seq")} == \
            {k: info[k] for k in ("frames_received", "frames_processed", "last_seq")}
        assert state_diff(reference, server.map_state()) == []
    finally:
        server.stop()


def test_a_log_that_stays_broken_is_not_trusted_at_a_restart_until_it_is_proven_on_disk(tmp_path, scene, reference):
    """The fsync fails (EIO) and so does the rewrite of the log; the server is killed and restarted while
    the disk still fails. The page cache may hold records the disk never got, so recovery fsyncs each
    segment before it trusts it: that fails, and the session is not restored (nothing of it served, its
    files left as they are; a request for it answers 404 / a reload UNAVAILABLE). Once the disk works, the
    next start restores it with every acknowledged frame and the client resumes: the map equals an
    uninterrupted run's."""
    import grpc
    from embodiedsplat_client import Client, iter_dataset

    eio = tmp_path / "io-error"
    data = tmp_path / "data"
    server = Server(data, "--snapshot-every-s", "0", "--snapshot-every-keyframes", "0", "--fsync", "batch")
    fault = f"fsync:EIO@{eio},recovery-fsync:EIO@{eio}"
    server.start(fault=fault)
    frames = list(iter_dataset(scene))
    log_dir = data / "sessions" / SID / "log"
    try:
        server.create_session()
        with Client(f"127.0.0.1:{server.grpc_port}", server.url) as c:
            s = c.session(SID)
            assert not s.stream(frames[:10]).rejected
            eio.touch()
            with pytest.raises(grpc.RpcError) as failed:        # its fsync failed, the rewrite's too
                s.add_frame(frames[10])
            assert failed.value.code() == grpc.StatusCode.UNAVAILABLE and "not durable" in failed.value.details()
            assert server.info()["last_seq"] == 9
        server.kill9()
        files = {p.name: p.read_bytes() for p in log_dir.iterdir()}
        server.start(fault=fault)                                # the disk still fails
        assert httpx.get(f"{server.url}/v1/sessions/{SID}", timeout=30).status_code == 404
        assert {p.name: p.read_bytes() for p in log_dir.iterdir()} == files     # nothing cut, nothing deleted
        server.kill9()
        eio.unlink()                                             # the disk works again
        server.start()
        info = server.info()
        assert info["recovery"]["last_seq"] >= 9 and info["recovery"]["dropped"] == []
        _finish(server, server.client(scene), reference, 9)
    finally:
        server.stop()


def _damaged_run(tmp_path, scene, damage, *flags):
    server = Server(tmp_path, *flags).start()
    server.create_session()
    cli = server.client(scene, "--limit", "20")
    assert cli.wait(120) == 0, cli.stderr.read()
    server.kill9()
    damage(tmp_path / "sessions" / SID)
    server.start()
    return server


def _record_offsets(seg: Path) -> list[int]:
    offsets, pos = [], SEG_HEADER_BYTES
    for _, payload in scan_segment(seg, 1 << 30).records:
        offsets.append(pos)
        pos += REC_HEADER_BYTES + len(payload)
    return offsets


def test_torn_tail_and_bit_flip_in_the_log(tmp_path, scene, reference):
    def flip_record_12(sdir):
        (_, seg), = list_segments(sdir / "log")
        data = bytearray(seg.read_bytes())
        data[_record_offsets(seg)[12] + REC_HEADER_BYTES + 100] ^= 0x04
        seg.write_bytes(bytes(data))

    server = _damaged_run(tmp_path / "flip", scene, flip_record_12)
    try:
        rec = server.info()["recovery"]
        assert rec["last_seq"] == 11 and rec["replayed"] == 12 and "checksum" in rec["dropped"][0]
        _finish(server, server.client(scene), reference, 11)   # the client sends 12.. again
    finally:
        server.stop()

    def tear(sdir):
        (_, seg), = list_segments(sdir / "log")
        os.truncate(seg, seg.stat().st_size - 10)

    server = _damaged_run(tmp_path / "torn", scene, tear)
    try:
        rec = server.info()["recovery"]
        assert rec["last_seq"] == 18 and "torn" in rec["dropped"][0] and rec["dropped_bytes"] > 0
        _finish(server, server.client(scene), reference, 18)
    finally:
        server.stop()


def test_bit_flip_in_the_newest_snapshot_falls_back(tmp_path, scene, reference):
    server = Server(tmp_path, "--snapshot-every-s", "0", "--snapshot-every-keyframes", "0").start()
    try:
        server.create_session()
        for limit in ("8", "16"):
            cli = server.client(scene, "--limit", limit)
            assert cli.wait(120) == 0, cli.stderr.read()
            server.map_state()                       # POST /snapshot: durable when it answers
        cli = server.client(scene, "--limit", "20")
        assert cli.wait(120) == 0, cli.stderr.read()
        server.kill9()
        snaps = sorted((tmp_path / "sessions" / SID).glob("snap-*.snap"))
        assert [p.name for p in snaps] == [f"snap-{8:020d}.snap", f"snap-{16:020d}.snap"]
        data = bytearray(snaps[-1].read_bytes())
        data[-1000] ^= 0x80
        snaps[-1].write_bytes(bytes(data))
        server.start()
        rec = server.info()["recovery"]
        assert rec["skipped_snapshots"] and rec["snapshot"] == snaps[0].name
        assert rec["replayed"] == 12 and rec["last_seq"] == 19           # the longer replay from seq 8 on
        _finish(server, server.client(scene), reference, 19)
    finally:
        server.stop()


def test_disk_full_refuses_frames_and_ingest_resumes_when_space_is_back(tmp_path, scene, reference):
    from embodiedsplat_server.framelog import read_log

    limit = 300_000
    server = Server(tmp_path, "--snapshot-every-s", "0", "--snapshot-every-keyframes", "0")
    server.start(max_file_bytes=limit)
    try:
        server.create_session()
        cli = server.client(scene)
        _, err = cli.communicate(timeout=120)
        assert cli.returncode == 0
        info = server.info()
        assert 0 < info["last_seq"] < N - 1 and info["frames_rejected"] == N - 1 - info["last_seq"]
        assert info["state"] == "open" and "File too large" in info["last_error"]
        assert "rejected" in err
        log_dir = tmp_path / "sessions" / SID / "log"
        assert all(p.stat().st_size <= limit for _, p in list_segments(log_dir))
        replay = read_log(log_dir, -1, 1 << 30, repair=False)       # the log stayed valid: whole records only
        assert replay.dropped == [] and replay.last_seq == info["last_seq"]
        r = httpx.post(f"{server.url}/v1/sessions/{SID}/snapshot", timeout=60)
        assert r.status_code in (200, 507), r.text                    # never a 5xx bug
        hard = resource.prlimit(server.proc.pid, resource.RLIMIT_FSIZE)[1]
        resource.prlimit(server.proc.pid, resource.RLIMIT_FSIZE, (hard, hard))
        _finish(server, server.client(scene), reference, info["last_seq"], refused=True)   # space is back
    finally:
        server.stop()


def test_sigterm_during_ingest_with_a_short_drain_loses_nothing(tmp_path, scene, reference):
    server = Server(tmp_path, "--drain-timeout-s", "0.05", "--snapshot-on-shutdown").start()
    try:
        server.create_session()
        cli = server.client(scene)
        _wait(lambda: _last_seq(server) >= 10)
        acked = _last_seq(server)
        server.proc.send_signal(signal.SIGTERM)          # frames still queued when the drain gives up
        assert server.proc.wait(120) == 0
        server.start()
        _finish(server, cli, reference, acked)
    finally:
        server.stop()
