"""Where a streamed frame's server CPU goes, by server thread (session worker, event loop, decode pool, ...).

    python bench/ingest_threads.py [--mode mapped|noop|noop-decode-all] [--frames 300] [--raw out.txt]
        [--server-setting NAME=VALUE ...]

Streams 7-Scenes frames as stored (``mapped``: with the supplied perception of ``bench/service.py``'s
``ingest_fps_mapped`` row; ``noop``: the no-op mapper with the keyframe test) into a server in its own
process and prints frames/s, the server's CPU ms per frame, and that CPU per thread, read from
``/proc/<pid>/task/*/stat``. Python threads carry no OS names, so the threads are named through a py-spy
recording taken during the run (``pip install py-spy``; without it the threads are listed by id); with
``--raw`` the recording's collapsed stacks (py-spy ``raw`` format) are kept for a closer look. Linux only.
Figures: docs/performance.md, "Session 6: service path".
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import service as B  # noqa: E402  (bench/service.py: the same frames and server as its ingest rows)

from embodiedsplat_client import Client  # noqa: E402


def thread_cpu_ms(pid: int) -> dict[str, float]:
    """CPU ms (user + system) of every thread of ``pid`` so far, by thread id."""
    tick_ms = 1e3 / os.sysconf("SC_CLK_TCK")
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            fields = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:   # the thread ended
            continue
        out[tid] = (int(fields[11]) + int(fields[12])) * tick_ms
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mode", choices=("mapped", "noop", "noop-decode-all"), default="mapped")
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--raw", type=Path, default=None, help="keep py-spy's collapsed stacks here")
    p.add_argument("--server-setting", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--repeats", type=int, default=1, help="streams into new sessions of the same server")
    args = p.parse_args(argv)
    for item in args.server_setting:
        name, _, value = item.partition("=")
        B.SERVER_SETTINGS[name] = value
    frames = B._frames(args.frames)
    kw = {}
    if args.mode == "mapped":
        frames = B._with_perception(frames)
    else:
        kw["mapper"] = args.mode
    spy_bin = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    have_spy = Path(spy_bin).exists()
    with tempfile.TemporaryDirectory() as tmp, B._server(tmp, False, **kw) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        raw = args.raw or Path(tmp) / "spy.txt"
        spy = None
        for rep in range(args.repeats):
            s = c.create_session()
            s.stream(frames[:2])                                   # warm-up, as bench/service.py
            if rep == args.repeats - 1 and have_spy:   # the last repeat is recorded and split by thread
                spy = subprocess.Popen([spy_bin, "record", "-p", str(svc.proc.pid), "-r", "250", "--threads", "-f",
                                        "raw", "-o", str(raw), "--nonblocking"], stdout=subprocess.DEVNULL,
                                       stderr=subprocess.DEVNULL)
                time.sleep(1.5)
            before = thread_cpu_ms(svc.proc.pid)
            t, c0, k0 = time.perf_counter(), svc.cpu_seconds(), time.process_time()
            result = s.stream(frames[2:], max_in_flight=256)
            dt = time.perf_counter() - t
            n = len(frames) - 2
            cpu = (svc.cpu_seconds() - c0) * 1e3 / n
            client = (time.process_time() - k0) * 1e3 / n
            after = thread_cpu_ms(svc.proc.pid)
            assert len(result.acks) == n and not result.rejected, result.rejected[:1]
            keyframes = sum(a.keyframe for a in result.acks)
            worker = {k: statistics.median([a.processing_ms for a in result.acks if a.keyframe == k] or [0.0])
                      for k in (True, False)}
            print(f"{args.mode} run {rep + 1}: {n / dt:.1f} frames/s, server CPU {cpu:.3f} ms/frame, client CPU "
                  f"{client:.3f} ms/frame, {keyframes} keyframes of {n}; worker wall per frame (median) "
                  f"keyframe {worker[True]:.1f} ms, skipped {worker[False]:.2f} ms; queue depth (median) "
                  f"{statistics.median(a.queue_depth for a in result.acks):.0f}; load {os.getloadavg()[0]:.2f}",
                  flush=True)
            s.close()
        names: dict[str, str] = {}
        if spy is not None:
            spy.send_signal(2)
            spy.wait(60)
            if raw.exists():
                for line in raw.read_text().splitlines():
                    m = re.match(r"thread \((\d+)\): ([^;]*)", line)
                    if m:
                        names[m.group(1)] = re.sub(r"[0-9a-f]{6,}$|_?\d+$", "#", m.group(2).split(" (")[0])
    by_name: dict[str, float] = {}
    for tid, ms in after.items():
        name = names.get(tid, "native / unnamed" if names else f"thread {tid}")
        by_name[name] = by_name.get(name, 0.0) + ms - before.get(tid, 0.0)
    print(f"{args.mode}: {n / dt:.1f} frames/s, server CPU {cpu:.3f} ms/frame, load {os.getloadavg()[0]:.2f}")
    for name, ms in sorted(by_name.items(), key=lambda kv: -kv[1]):
        if ms > 0:
            print(f"  {name:28s} {ms / n:.3f} ms/frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
