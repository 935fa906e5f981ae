"""The fault suite: a server subprocess, the real client CLI (``embodiedsplat-client stream --resume``) and a
synthetic scene. The server is killed with SIGKILL at several points (between frames, mid-stream, while
snapshots are written, during restore) and restarted on the same ports; the client reconnects and resumes.
In every trial: every frame acknowledged before the kill survives, none is applied twice, and the final
map equals an uninterrupted run's, bit for bit. Damaged logs and snapshots (torn tail, bit flips) are
recovered up to the damage, the damage is reported, and a resuming client fills in the rest."""

from __future__ import annotations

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

    def start(self, wait: bool = True, max_file_bytes: int | None = None) -> Server:
        cmd = [sys.executable, "-m", "embodiedsplat_server", "--grpc-host", "127.0.0.1", "--grpc-port",
               str(self.grpc_port), "--http-host", "127.0.0.1", "--http-port", str(self.http_port), "--data-dir",
               str(self.data_dir), "--perception", "supplied", "--no-snapshot-on-shutdown", "--no-warm-up", *self.flags]
        limit = None
        if max_file_bytes is not None:     # a disk that is "full" for files above this size (EFBIG)
            def limit():
                resource.setrlimit(resource.RLIMIT_FSIZE, (max_file_bytes, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=ENV, text=True,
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
