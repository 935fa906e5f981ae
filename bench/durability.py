"""Durability benchmark: what the frame log and snapshots cost, how fast recovery is, and kill -9 trials.

    python bench/durability.py --json bench-durability.json [--frames 400] [--trials 3] [--ingest-frames raw]

- ``ingest_fps_fsync_{off,batch,always}``: frames through gRPC -> frame log -> no-op mapper, one session,
  ``--repeats`` runs per mode interleaved (off, batch, always, off, ...), the median of each
  (target: batch >= 90 % of off; ``batch_vs_off``, the ratio of the medians, and ``batch_vs_off_paired``,
  the median of each batch run over the off run just before it). ``--ingest-frames raw`` (default): 320x240 frames
  with uncompressed images (384 KB, nearly free to decode: the log's own cost shows); ``dataset``:
  7-Scenes frames as stored (JPEG + PNG16: decode-bound). ``ingest_frames`` says which ran.
  ``fsyncs_per_s_*``, ``disk_bytes_per_frame``.
- ``disk_fsync_mb_per_s_{before,after}``: what the disk writes durably, probed around the ingest runs;
  ``batch_mb_per_s``: what ``batch`` wrote. When the second nears the first, durable ingest is
  disk-bound (no fsync policy can beat the disk; ``off`` never waits for it).
- ``log_batch_vs_off_paired``: the frame log alone (no server, no client): a writer paced at ``--log-rate``
  frames/s with ``--window`` records not durable yet, ``batch`` against ``off`` (paired runs, the median):
  whether group commit keeps the pace of a worker that fast on this disk. ``log_ack_ms_median_batch``:
  write to durable.
- ``recovery_s_per_1k_frames``: start-up of a server whose session has ``--frames`` logged frames and no
  snapshot (log scan + CRC + decode + no-op apply), per 1,000 frames. ``recovery_s_per_gb_snapshot``:
  loading a snapshot of an engine map, per GB.
- ``snapshot_pause_p99_ms``: p99 of what a snapshot adds to a frame that changes the map (keyframes fused
  into a map of ~``--gaussians`` while ``--snapshots`` snapshots are taken back to back): the frame's wait
  for the session lock plus its copy-on-write saves of the rows it overwrites, over the frames that overlap
  a snapshot's lock hold or copy (``snapshot_pause_frames`` of them); ``snapshot_lock_p99_ms``: the
  session lock's hold (what queries wait for). ``*_before``: the same, interleaved in the same run, with the
  whole state copied under the lock (no deferred copies).
- ``kill9_trials`` / ``kill9_frames_lost``: a server subprocess killed with SIGKILL mid-stream and
  restarted, the client resuming; frames acknowledged before the kill and missing after recovery.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
from _common import add_json_argument, machine_info
from embodiedsplat_client import Client, encode_frame
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.settings import Settings

ROOT = Path(__file__).resolve().parents[1]


def _settings(tmp, **kw) -> Settings:
    return Settings(**{"grpc_host": "127.0.0.1", "grpc_port": 0, "http_host": "127.0.0.1", "http_port": 0,
                       "data_dir": tmp, "perception": "supplied", "log_level": "warning",
                       "snapshot_on_shutdown": False, "queue_size": 32, "snapshot_every_s": 0,
                       "snapshot_every_keyframes": 0} | kw)


def _frames(n: int, seed: int = 0, kind: str = "raw", size: tuple[int, int] = (320, 240)) -> tuple[list, str]:
    """``raw``: 320x240 frames with raw (uncompressed) images, 384 KB each, nearly free to decode: what the
    frame log itself costs. ``dataset``: 7-Scenes frames as stored (JPEG + 16-bit PNG, what a client sends),
    cycled to ``n`` with new seqs (raw frames when the sample is absent)."""
    from embodiedsplat.datasets import default_data_root

    kitchen = Path(default_data_root()) / "7scenes-redkitchen"
    if kind == "dataset" and (kitchen / "frame-000000.color.jpg").exists():
        from embodiedsplat_client import iter_dataset

        base = list(iter_dataset(kitchen, limit=min(n, 100)))
        out = []
        for i in range(n):
            f = type(base[0])()
            f.CopyFrom(base[i % len(base)])
            f.seq = i
            out.append(f)
        return out, "7scenes-redkitchen (JPEG + PNG16 as stored)"
    rng = np.random.default_rng(seed)
    W, H = size
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = rng.integers(500, 4000, (H, W), dtype=np.uint16)
    return [encode_frame(seq=i, pose=np.eye(4), intrinsics=(0.9 * W, 0.9 * W, W / 2, H / 2), color=rgb, depth=depth)
            for i in range(n)], f"synthetic raw {W}x{H}"


def disk_fsync_mb_per_s(tmp: Path, mb: int = 64) -> float:
    """What the data dir's disk writes durably (1 MiB writes, one fsync): the ceiling of durable ingest
    (frames/s <= this / frame MB under --fsync batch / always; --fsync off never waits for the disk)."""
    tmp.mkdir(parents=True, exist_ok=True)
    path, chunk = tmp / "probe", os.urandom(1 << 20)
    t0 = time.perf_counter()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    try:
        for _ in range(mb):
            os.write(fd, chunk)
        os.fsync(fd)
    finally:
        os.close(fd)
        path.unlink()
    return mb * 1.048576 / (time.perf_counter() - t0)


def ingest(mode: str, frames, tmp: Path, window: int = 64) -> dict:
    with ServiceThread(_settings(tmp, fsync=mode, mapper="noop")) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session("bench")
        s.stream(frames[:20])                        # warm up (connections, first segment)
        rest = [f for f in frames[20:]]
        t0 = time.perf_counter()
        acks = s.stream(rest, max_in_flight=window).acks
        dt = time.perf_counter() - t0
        session = svc.manager.get("bench")
        fsyncs = session.log.fsyncs
        disk = sum(p.stat().st_size for p in (tmp / "sessions" / "bench" / "log").iterdir())
    assert len(acks) == len(rest) and all(a.durable == (mode != "off") for a in acks)
    return {"fps": len(rest) / dt, "fsyncs_per_s": fsyncs / dt, "disk_bytes_per_frame": disk / len(frames)}


def log_paced(mode: str, tmp: Path, rate: float, window: int, n: int, size: int) -> dict:
    """The frame log alone, no server: a writer paced at ``rate`` records/s of ``size`` bytes (a worker that
    fast), at most ``window`` records not durable yet (a client's window). What group commit costs a worker
    of that pace: ``off`` keeps the pace unless the writes block."""
    from embodiedsplat_server.framelog import FrameLog

    payload = os.urandom(size)
    fl = FrameLog(tmp, fsync=mode)
    slots = threading.Semaphore(window)
    lat: list[float] = []
    t0 = time.perf_counter()
    for i in range(n):
        slots.acquire()
        wait = t0 + i / rate - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        fl.append(i, payload)
        ts = time.perf_counter()
        fl.when_durable(lambda _err, ts=ts: (lat.append(time.perf_counter() - ts), slots.release()))
    for _ in range(window):
        slots.acquire()
    dt = time.perf_counter() - t0
    fsyncs = fl.fsyncs
    fl.close()
    return {"fps": n / dt, "fsyncs": fsyncs, "ack_ms": statistics.median(lat) * 1e3}


def log_runs(out: dict, tmp: Path, args) -> None:
    size = int(out["frame_bytes"])
    runs: dict[str, list[dict]] = {"off": [], "batch": []}
    for rep in range(args.repeats):
        for mode in runs:
            runs[mode].append(log_paced(mode, tmp / f"log-{mode}-{rep}", args.log_rate, args.window, 3 * args.frames, size))
    out["log_rate"] = args.log_rate
    for mode, rs in runs.items():
        out[f"log_fps_{mode}_runs"] = [round(r["fps"], 1) for r in rs]
    out["log_fsyncs_per_run_batch"] = [r["fsyncs"] for r in runs["batch"]]
    out["log_ack_ms_median_batch"] = statistics.median(r["ack_ms"] for r in runs["batch"])
    out["log_batch_vs_off_paired"] = statistics.median(b["fps"] / o["fps"] for o, b in zip(runs["off"], runs["batch"]))


def recovery(frames, tmp: Path) -> float:
    with ServiceThread(_settings(tmp, mapper="noop")) as svc, Client(svc.grpc_target, svc.http_url) as c:
        c.create_session("rec").stream(frames)
    t0 = time.perf_counter()
    with ServiceThread(_settings(tmp, mapper="noop")) as svc:
        dt = time.perf_counter() - t0
        assert svc.manager.get("rec").recovery["replayed"] == len(frames)
    t1 = time.perf_counter()                                    # the same start with nothing to recover
    with ServiceThread(_settings(tmp / "empty", mapper="noop")):
        base = time.perf_counter() - t1
    return max(0.0, dt - base) / len(frames) * 1000


def snapshot_pause(tmp: Path, snapshots: int, gaussians: int) -> dict:
    """Engine map of ~gaussians Gaussians; keyframes that revisit it (each fuses ~20k rows in place) stream
    in while snapshots are taken back to back. Per frame that overlaps a snapshot's lock hold or copy: the
    time it waited for the session lock plus the time it spent saving rows for the copy (copy-on-write),
    i.e. what the snapshot added to it. Variants interleaved: "before" copies the whole state under the
    lock (``state_dict()``), "after" the small state under it and the rest outside (deferred copies)."""
    from embodiedsplat.gaussians import GaussianStore
    from embodiedsplat.io.snapshot import load_snapshot

    rng = np.random.default_rng(1)
    H, W = 240, 320
    builds = max(1, gaussians // 20000)

    def wall(i: int, x: float):
        pose = np.eye(4)
        pose[0, 3] = x                                    # 5 m apart: every frame is a keyframe
        return encode_frame(seq=i, pose=pose, intrinsics=(288, 288, 160, 120),
                            color=rng.integers(0, 255, (H, W, 3), dtype=np.uint8),
                            depth=rng.integers(1990, 2010, (H, W), dtype=np.uint16),   # a wall 2 m away
                            instance_ids=np.zeros((H, W), np.int32),
                            instance_features=np.eye(8, dtype=np.float32)[:1], embedding_space="b")

    frames = [wall(i, 5.0 * i) for i in range(builds)]
    revisits = [wall(builds + j, 5.0 * (j % builds)) for j in range(12 * snapshots)]   # fused in place
    added: list[list[float]] = []                         # per frame: start, end, added, lock wait, saves (ms)
    windows: list[tuple[float, float, str]] = []          # per snapshot: (start, copy done, variant)
    holds: dict[str, list[float]] = {"before": [], "after": []}
    local = threading.local()
    will_write = GaussianStore.will_write

    def timed_will_write(self, rows):                     # what a frame spends saving rows for a copy
        t = time.perf_counter()
        try:
            return will_write(self, rows)
        finally:
            local.cow = getattr(local, "cow", 0.0) + time.perf_counter() - t

    with ServiceThread(_settings(tmp)) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session("snap")
        s.stream(frames)
        session = svc.manager.get("snap")
        lock, worker = session.lock, session.worker

        class Timed:
            def __enter__(self):
                t = time.perf_counter()
                lock.acquire()
                local.t_wait, local.t_in, local.cow = t, time.perf_counter(), 0.0

            def __exit__(self, *exc):
                end = time.perf_counter()
                if threading.current_thread() is worker:
                    wait, cow = (local.t_in - local.t_wait) * 1e3, local.cow * 1e3
                    if session._applying or not added:     # the frame's hold (the map changes under it)
                        added.append([local.t_wait, end, wait + cow, wait, cow])
                    else:                                  # its counters, just after: its wait counts too
                        added[-1][1:4] = [end, added[-1][2] + wait, added[-1][3] + wait]
                else:
                    local.hold = (end - local.t_in) * 1e3
                lock.release()

        session.lock = Timed()
        GaussianStore.will_write = timed_will_write
        deferred_ok = session._deferred_ok
        streamed: list = []
        streamer = threading.Thread(target=lambda: streamed.append(s.stream(revisits, max_in_flight=4)))
        try:
            streamer.start()
            time.sleep(1.0)
            for i in range(2 * snapshots):
                variant = ("before", "after")[(i + i // 2) % 2]       # before, after, after, before, ...
                session._deferred_ok = deferred_ok and variant == "after"
                t0 = time.perf_counter()
                path = session.snapshot()
                windows.append((t0, t0 + session.snapshot_timing["copy_ms"] / 1e3, variant))
                holds[variant].append(local.hold)
                if not streamer.is_alive():
                    break
            streamer.join()
            assert streamed and not streamed[0].rejected, "frames were refused during the snapshots"
        finally:
            GaussianStore.will_write = will_write
            session.lock, session._deferred_ok = lock, deferred_ok
        size = path.stat().st_size
        n = session.num_gaussians
    t0 = time.perf_counter()
    load_snapshot(path)
    load_s = time.perf_counter() - t0
    out = {"gaussians": n, "snapshot_bytes": size, "recovery_s_per_gb_snapshot": load_s / (size / 1e9)}
    for variant in ("before", "after"):
        rows = [r for r in added if any(v == variant and r[0] < e and r[1] > s0 for s0, e, v in windows)]
        hit = [r[2] for r in rows]
        out[f"pause_frames_{variant}"] = len(hit)
        for k, what in ((3, "wait"), (4, "cow")):
            out[f"pause_{what}_p99_ms_{variant}"] = float(np.percentile([r[k] for r in rows], 99)) if rows else float("nan")
        out[f"pause_p99_ms_{variant}"] = float(np.percentile(hit, 99)) if hit else float("nan")
        out[f"pause_median_ms_{variant}"] = statistics.median(hit) if hit else float("nan")
        out[f"lock_p99_ms_{variant}"] = float(np.percentile(holds[variant], 99)) if holds[variant] else float("nan")
        out[f"lock_median_ms_{variant}"] = statistics.median(holds[variant]) if holds[variant] else float("nan")
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def kill9(frames, tmp: Path, trials: int) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(str(ROOT / p) for p in ("src", "server", "client/src")))
    lost_total = 0
    for t in range(trials):
        data = tmp / f"trial{t}"
        gp, hp = _free_port(), _free_port()
        cmd = [sys.executable, "-m", "embodiedsplat_server", "--grpc-host", "127.0.0.1", "--grpc-port", str(gp),
               "--http-host", "127.0.0.1", "--http-port", str(hp), "--data-dir", str(data), "--mapper", "noop",
               "--perception", "supplied", "--log-level", "warning", "--no-snapshot-on-shutdown"]

        def start():
            p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, text=True)
            while "grpc port" not in p.stdout.readline():
                assert p.poll() is None, "server exited"
            return p

        proc = start()
        acked: list[int] = []
        with Client(f"127.0.0.1:{gp}", f"http://127.0.0.1:{hp}") as c:
            s = c.create_session("k")
            kill_at = len(frames) // 4 + t * len(frames) // (2 * trials)
            state = {"proc": proc}

            def on_ack(ack):
                acked.append(ack.seq)
                if len(acked) == kill_at:
                    state["killed_after"] = max(acked)
                    state["proc"].send_signal(signal.SIGKILL)
                    state["proc"].wait()
                    threading.Thread(target=lambda: state.update(proc=start()), daemon=True).start()

            s.stream(frames, on_ack=on_ack)
            info = httpx.get(f"http://127.0.0.1:{hp}/v1/sessions/k", timeout=30).json()
        recovered_last = info["recovery"]["last_seq"]
        lost_total += sum(1 for seq in acked if seq <= state["killed_after"] and seq > recovered_last)
        assert info["last_seq"] == frames[-1].seq and info["frames_processed"] >= len(frames) - kill_at
        state["proc"].send_signal(signal.SIGTERM)
        state["proc"].wait(60)
    return {"kill9_trials": trials, "kill9_frames_lost": lost_total}


def ingest_runs(out: dict, frames, tmp: Path, args) -> None:
    out["disk_fsync_mb_per_s_before"] = disk_fsync_mb_per_s(tmp / "probe")
    runs: dict[str, list[dict]] = {"off": [], "batch": [], "always": []}
    for rep in range(args.repeats):              # interleaved: load drifts hit every mode alike
        for mode in runs:
            runs[mode].append(ingest(mode, frames, tmp / f"ingest-{mode}-{rep}", args.window))
    for mode, rs in runs.items():
        out[f"ingest_fps_fsync_{mode}"] = statistics.median(r["fps"] for r in rs)
        out[f"ingest_fps_fsync_{mode}_runs"] = [round(r["fps"], 1) for r in rs]
        out[f"fsyncs_per_s_{mode}"] = statistics.median(r["fsyncs_per_s"] for r in rs)
        out["disk_bytes_per_frame"] = rs[-1]["disk_bytes_per_frame"]
    out["disk_fsync_mb_per_s_after"] = disk_fsync_mb_per_s(tmp / "probe")
    out["batch_vs_off"] = out["ingest_fps_fsync_batch"] / out["ingest_fps_fsync_off"]
    # each batch run against the off run just before it (the same load, seconds apart), the median
    out["batch_vs_off_paired"] = statistics.median(b["fps"] / o["fps"] for o, b in zip(runs["off"], runs["batch"]))
    out["loadavg_1m_during_ingest"] = os.getloadavg()[0]
    out["batch_mb_per_s"] = out["ingest_fps_fsync_batch"] * out["frame_bytes"] / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3, help="ingest runs per fsync mode (the median is reported)")
    ap.add_argument("--snapshots", type=int, default=10)
    ap.add_argument("--gaussians", type=int, default=300_000)
    ap.add_argument("--window", type=int, default=64,
                    help="the client's in-flight window (frames sent, not acknowledged yet; the library's default "
                    "is 64): durable modes need frames/s x fsync latency of them in flight to keep the pace of off")
    ap.add_argument("--ingest-only", action="store_true", help="only the ingest and disk figures")
    ap.add_argument("--snapshot-only", action="store_true", help="only the snapshot pause figures")
    ap.add_argument("--log-rate", type=float, default=500.0,
                    help="records/s of the paced writer of the log-alone figures (log_*; 0: skip them)")
    ap.add_argument("--frame-size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"),
                    help="size of the raw ingest frames")
    ap.add_argument("--ingest-frames", choices=("raw", "dataset"), default="raw",
                    help="raw: uncompressed 320x240 images (the log's own cost); dataset: 7-Scenes JPEG + PNG")
    add_json_argument(ap)
    args = ap.parse_args()
    frames, kind = _frames(args.frames, kind=args.ingest_frames, size=tuple(args.frame_size))
    out: dict = {"machine": machine_info(), "frames": args.frames, "ingest_frames": kind, "window": args.window,
                 "frame_bytes": statistics.mean(f.ByteSize() for f in frames)}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if not args.snapshot_only:
            ingest_runs(out, frames, tmp, args)
            if args.log_rate > 0:
                log_runs(out, tmp, args)
        if not args.ingest_only:
            if not args.snapshot_only:
                out["recovery_s_per_1k_frames"] = recovery(frames, tmp / "recovery")
            snap = snapshot_pause(tmp / "snapshot", args.snapshots, args.gaussians)
            # what a snapshot adds to a frame that changes the map (lock wait + its copy-on-write saves)
            out["snapshot_pause_p99_ms"] = snap["pause_p99_ms_after"]
            out["snapshot_pause_median_ms"] = snap["pause_median_ms_after"]
            out["snapshot_pause_frames"] = snap["pause_frames_after"]
            out["snapshot_pause_lock_wait_p99_ms"] = snap["pause_wait_p99_ms_after"]
            out["snapshot_pause_cow_p99_ms"] = snap["pause_cow_p99_ms_after"]
            out["snapshot_pause_p99_ms_before"] = snap["pause_p99_ms_before"]
            out["snapshot_pause_median_ms_before"] = snap["pause_median_ms_before"]
            out["snapshot_pause_frames_before"] = snap["pause_frames_before"]
            # the session lock's hold: what queries wait for
            out["snapshot_lock_p99_ms"] = snap["lock_p99_ms_after"]
            out["snapshot_lock_median_ms"] = snap["lock_median_ms_after"]
            out["snapshot_lock_p99_ms_before"] = snap["lock_p99_ms_before"]
            out["snapshot_lock_median_ms_before"] = snap["lock_median_ms_before"]
            out["snapshot_gaussians"], out["snapshot_bytes"] = snap["gaussians"], snap["snapshot_bytes"]
            out["recovery_s_per_gb_snapshot"] = snap["recovery_s_per_gb_snapshot"]
            out["loadavg_1m_after_snapshots"] = os.getloadavg()[0]
            if not args.snapshot_only:
                out.update(kill9(frames, tmp / "kill9", args.trials))
    width = max(len(k) for k in out)
    for k, v in out.items():
        if k != "machine":
            print(f"{k:<{width}}  {v:.3f}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
