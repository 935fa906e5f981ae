"""Load test of the service: concurrent REST queries while a client streams frames, then RSS over
create / stream / query / delete cycles.

    python bench/load.py --json bench-load.json [--seconds 60] [--clients 16] [--cycles 10]

A server subprocess (``python -m embodiedsplat_server``, real mapper, supplied perception) on loopback.

- Load phase (``--seconds``): ``--clients`` async query clients (httpx.AsyncClient, one keep-alive
  connection each) POST /v1/sessions/{id}/query (one embedding, top_k=10) in a closed loop on a session
  that one streaming client (gRPC StreamFrames, a thread) feeds at the same time: the 7-Scenes sample as
  stored when $EMBODIEDSPLAT_DATA has it, else synthetic raw frames (``frames`` says which).
  ``errors``: failed requests of any kind (transport errors, non-200 answers, REJECTED acks, a stream
  that ended with an error); ``server_errors``: the 5xx answers and gRPC INTERNAL / UNKNOWN among them.
  ``query_p50_ms`` / ``query_p99_ms``: client-side latency of the successful queries.
- Cycle phase (``--cycles``): create a session, stream ``--cycle-frames`` frames, 10 queries, DELETE;
  the server's VmRSS (/proc/<pid>/status) after every cycle. ``rss_growth_mb_cycles``: last minus first
  (the first cycle is the warm one: allocator pools and caches filled), ``rss_mb_cycles`` the series.
Exit status 1 when any request failed or ``rss_growth_mb_cycles`` is over ``--max-rss-growth-mb``
(default 50 MiB, the stated bound; ``ok`` in the JSON). The client shares the machine's cores with the server: on a 2-core box the latencies include that.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
from _common import machine_info, print_table
from embodiedsplat_client import Client, pb
from service import ServerProcess, _frames, _p99, _settings, _with_perception, frame_source

DIM = 16   # the supplied features of service._with_perception
SERVER_GRPC = {grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN}


def rss_mb(pid: int) -> float:
    """Resident set size of process ``pid`` in MiB (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS in /proc/{pid}/status")


class Tally:
    """Thread-safe counts of the outcomes of every request the generator made."""

    def __init__(self):
        self.lock = threading.Lock()
        self.errors = self.server_errors = 0
        self.samples: list[str] = []

    def error(self, what: str, server: bool = False) -> None:
        with self.lock:
            self.errors += 1
            self.server_errors += server
            if len(self.samples) < 5:
                self.samples.append(what[:300])


def looped(base: list[pb.Frame], start: int, deadline: float | None = None, count: int | None = None):
    """Frames of ``base`` again and again with increasing seq from ``start`` until ``deadline`` / ``count``."""
    i = 0
    while (deadline is None or time.monotonic() < deadline) and (count is None or i < count):
        f = pb.Frame()
        f.CopyFrom(base[i % len(base)])
        f.seq = start + i
        i += 1
        yield f


def stream_into(session, frames, tally: Tally) -> int:
    """Stream ``frames``; counts REJECTED acks and a failed stream as errors. Returns the acks received."""
    try:
        result = session.stream(frames, max_in_flight=8)
    except grpc.RpcError as e:
        tally.error(f"stream: {e.code().name} {e.details()}", server=e.code() in SERVER_GRPC)
        return 0
    for a in result.rejected:
        tally.error(f"ack STATUS_REJECTED seq {a.seq}: {a.error}", server=a.code in (13, 2))
    return len(result.acks)


async def query_clients(url: str, path: str, clients: int, deadline: float, tally: Tally, seed: int = 0,
                        dim: int = DIM):
    """``clients`` closed-loop query clients until ``deadline``; the latencies (ms) of the successful ones.
    Random ``dim``-dimensional embeddings (the map's feature size)."""
    rng = np.random.default_rng(seed)
    bodies = [json.dumps({"embedding": e.tolist(), "top_k": 10}).encode()
              for e in rng.standard_normal((64, dim)).astype(np.float32)]
    headers = {"content-type": "application/json"}
    lat: list[float] = []

    async def one(k: int) -> None:
        async with httpx.AsyncClient(base_url=url, timeout=120) as http:
            j = k
            while time.monotonic() < deadline:
                t = time.perf_counter()
                try:
                    r = await http.post(path, content=bodies[j % len(bodies)], headers=headers)
                except httpx.HTTPError as e:
                    tally.error(f"query: {type(e).__name__} {e}")
                    continue
                finally:
                    j += clients
                if r.status_code != 200:
                    tally.error(f"query: HTTP {r.status_code} {r.text}", server=r.status_code >= 500)
                    continue
                lat.append((time.perf_counter() - t) * 1e3)

    await asyncio.gather(*(one(k) for k in range(clients)))
    return lat


def load_phase(svc, c: Client, base: list[pb.Frame], seconds: float, clients: int, tally: Tally) -> dict:
    s = c.create_session("load")
    stream_into(s, base[:3], tally)                         # a map to query before the clock starts
    s.query(embedding=np.eye(DIM)[0].tolist())
    deadline = time.monotonic() + seconds
    acks = [0]
    streamer = threading.Thread(target=lambda: acks.__setitem__(0, stream_into(s, looped(base, 3, deadline), tally)))
    t0 = time.monotonic()
    streamer.start()
    lat = asyncio.run(query_clients(svc.http_url, f"/v1/sessions/{s.id}/query", clients, deadline, tally))
    streamer.join()
    wall = time.monotonic() - t0
    lat.sort()
    stats = s.stats()
    c.http.delete(f"/v1/sessions/{s.id}")
    return {"queries": len(lat), "queries_per_s": round(len(lat) / wall, 1),
            "query_p50_ms": round(statistics.median(lat), 2) if lat else float("nan"),
            "query_p99_ms": round(_p99(lat), 2) if lat else float("nan"),
            "frames_streamed": acks[0], "frames_per_s": round(acks[0] / wall, 2),
            "load_session_gaussians": stats["num_gaussians"]}


def cycle_phase(svc, c: Client, base: list[pb.Frame], cycles: int, frames: int, tally: Tally) -> list[float]:
    rss = []
    q = np.eye(DIM)[0].tolist()
    for i in range(cycles):
        s = c.create_session(f"cycle-{i}")
        stream_into(s, looped(base, 0, count=frames), tally)
        for _ in range(10):
            r = c.http.post(f"/v1/sessions/{s.id}/query", json={"embedding": q, "top_k": 10})
            if r.status_code != 200:
                tally.error(f"cycle query: HTTP {r.status_code} {r.text}", server=r.status_code >= 500)
        r = c.http.delete(f"/v1/sessions/{s.id}")
        if r.status_code != 204:
            tally.error(f"delete: HTTP {r.status_code} {r.text}", server=r.status_code >= 500)
        rss.append(round(rss_mb(svc.proc.pid), 1))
    return rss


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", type=Path, default=None, help="also write the results as JSON to PATH")
    p.add_argument("--seconds", type=float, default=60.0, help="length of the load phase")
    p.add_argument("--clients", type=int, default=16, help="concurrent query clients")
    p.add_argument("--cycles", type=int, default=10, help="create / stream / query / delete cycles")
    p.add_argument("--cycle-frames", type=int, default=10, help="frames streamed per cycle")
    p.add_argument("--device", default="cpu")
    p.add_argument("--max-rss-growth-mb", type=float, default=50.0,
                   help="the bound: exit status 1 when rss_growth_mb_cycles is over it or any request failed")
    args = p.parse_args(argv)

    base = _with_perception(_frames(200))
    tally = Tally()
    out: dict = {"frames": frame_source(), "clients": args.clients, "seconds": args.seconds, "cycles": args.cycles,
                 "cycle_frames": args.cycle_frames, "device": args.device}
    with tempfile.TemporaryDirectory() as tmp, ServerProcess(_settings(tmp, device=args.device)) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        out["rss_mb_start"] = round(rss_mb(svc.proc.pid), 1)
        out |= load_phase(svc, c, base, args.seconds, args.clients, tally)
        out["rss_mb_after_load"] = round(rss_mb(svc.proc.pid), 1)
        rss = cycle_phase(svc, c, base, args.cycles, args.cycle_frames, tally)
    out |= {"rss_mb_cycles": rss, "rss_growth_mb_cycles": round(rss[-1] - rss[0], 1) if rss else 0.0,
            "errors": tally.errors, "server_errors": tally.server_errors, "error_samples": tally.samples,
            "max_rss_growth_mb": args.max_rss_growth_mb, "machine": machine_info()}
    out["ok"] = out["errors"] == 0 and out["rss_growth_mb_cycles"] <= args.max_rss_growth_mb
    print(f"frames: {out['frames']}")
    print_table([(k, out[k]) for k in ("errors", "server_errors", "queries", "queries_per_s", "query_p50_ms",
                                        "query_p99_ms", "frames_streamed", "frames_per_s", "rss_mb_start",
                                        "rss_mb_after_load", "rss_growth_mb_cycles")], ("metric", "value"))
    print(f"rss_mb_cycles: {rss}")
    if tally.samples:
        print("error samples:", *tally.samples, sep="\n  ")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    if not out["ok"]:
        print(f"FAILED: {out['errors']} errors, RSS growth {out['rss_growth_mb_cycles']} MiB "
              f"(bound {args.max_rss_growth_mb} MiB)")
    return 0 if out["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
