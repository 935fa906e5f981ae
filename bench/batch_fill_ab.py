"""Query batch fill window A/B: the realistic row of bench/service.py, servers with different
``--query-batch-fill-ms`` queried in alternation, so that the load of a shared machine hits them alike.

    python bench/batch_fill_ab.py [--fill 0 20] [--rounds 3] [--requests 20] [--clients 16] [--passes 2]
        [--tree DIR ...] [--json F]

One server process per variant (a fill value, or ``--tree DIR``: another checkout's server with its own default),
each building the same map (the 7-Scenes stream replayed ``--passes`` times, as bench/service.py's realistic
row). Then ``--rounds`` rounds; in each, every server in turn (the order reversed every other round) gets the
same ``--clients`` x ``--requests`` closed-loop queries (fresh vectors near the map's features, top_k 10, 3
boxes) while a second client streams the next frames of another kitchen copy into its session at
``--stream-fps``: the maps grow alike. Per phase: p50 / p99, queries/s, server CPU per query, the server's
stage p50 / p99 (``batch_queries``, ``batch_wait``, ``batch_fill``, ``score_select``) and the 1-min load.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

import numpy as np
from embodiedsplat_client import Client

sys.path.insert(0, str(Path(__file__).resolve().parent))
import service  # noqa: E402  (bench/service.py: the realistic row's map, stream and load generator)


class _Frames:
    """An iterator of frames that a stopped stream can give its last, unsent frame back to."""

    def __init__(self, frames):
        self.frames, self.back = iter(frames), deque()

    def __iter__(self):
        return self

    def __next__(self):
        return self.back.popleft() if self.back else next(self.frames)


class _Stream(service.PacedStream):
    def _on_halt(self, frame) -> None:
        self.frames.back.append(frame)   # the next phase sends it: no sequence gap


class _TreeServer(service.ServerProcess):
    """The server of another checkout: its src / server / client on the path (this tree's settings model
    only writes the flags that differ from their defaults)."""

    def __init__(self, tree: Path, settings, **kw):
        super().__init__(settings, **kw)
        self.tree = tree

    def __enter__(self):
        old = os.environ.get("PYTHONPATH")
        os.environ["PYTHONPATH"] = os.pathsep.join(str(self.tree / p) for p in ("src", "server", "client/src"))
        try:
            return super().__enter__()
        finally:
            if old is None:
                del os.environ["PYTHONPATH"]
            else:
                os.environ["PYTHONPATH"] = old


def _server_in(tree: Path | None, tmp: str, **kw):
    if tree is None:
        return service._server(tmp, False, **kw)
    return _TreeServer(tree, service._settings(tmp, **kw), start_timeout_s=600.0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fill", type=float, nargs="*", default=[0.0, 20.0], help="fill windows (ms), one server each")
    p.add_argument("--tree", type=Path, action="append", default=[],
                   help="also a server of this checkout (e.g. the old tree), with its defaults")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--requests", type=int, default=20, help="queries per client per phase")
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--passes", type=int, default=2)
    p.add_argument("--dim", type=int, default=512)
    p.add_argument("--stream-fps", type=float, default=30.0, help="0: no concurrent stream")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    variants = [(f"fill {f:g}", None, {"query_batch_fill_ms": f}) for f in args.fill]
    variants += [(f"tree {t}", t.resolve(), {}) for t in args.tree]
    out: dict = {"variants": [v[0] for v in variants], "phases": []}
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        servers = []
        for i, (name, tree, kw) in enumerate(variants):
            svc = _server_in(tree, f"{tmp}/{i}", **kw)
            stack.enter_context(svc)
            c = stack.enter_context(Client(svc.grpc_target, svc.http_url))
            s = c.create_session()
            rng = np.random.default_rng(1)     # the same map in every server
            features: list = []
            t = time.perf_counter()
            built = s.stream(service.kitchen_replay(range(args.passes), args.dim, rng, features=features),
                             max_in_flight=16)
            assert not built.rejected, built.rejected[:1]
            frames = _Frames(service.kitchen_replay(range(args.passes, args.passes + 4), args.dim, rng,
                                                    start_seq=len(built.acks)))
            print(f"{name}: {s.stats()['num_gaussians']} Gaussians in {time.perf_counter() - t:.0f} s", flush=True)
            servers.append((name, svc, s, frames, np.asarray(features)))
        qrng = np.random.default_rng(2)
        for _, _, s, _, _ in servers:   # warm-up
            for e in servers[0][4][:2]:
                s.query(embedding=e.tolist())
        for r in range(args.rounds):
            targets = servers[0][4]
            pick = targets[qrng.integers(0, len(targets), args.clients * args.requests)]
            q = pick + 0.5 * qrng.standard_normal(pick.shape).astype(np.float32) / np.sqrt(args.dim)
            bodies = [json.dumps({"embedding": e.tolist(), "top_k": 10, "boxes": 3}).encode() for e in q]
            order = servers if r % 2 == 0 else servers[::-1]
            for name, svc, s, frames, _ in order:
                load = os.getloadavg()[0]
                stream = _Stream(svc, s.id, frames, args.stream_fps) if args.stream_fps > 0 else None
                if stream is not None:
                    stream.start()
                    time.sleep(1.0)
                res = service.run_queries(svc, s.id, bodies, args.clients, args.requests)
                lag = stream.stop() if stream is not None else {"stream_lag_frames": None}
                a, b = res["server_p50_ms"], res["server_p99_ms"]
                row = {"round": r, "variant": name, "load_1min": round(load, 2), "p50_ms": round(res["p50_ms"], 1),
                       "p99_ms": round(res["p99_ms"], 1), "throughput_per_s": res["throughput_per_s"],
                       "server_cpu_ms": res["cpu_ms_per_request"]["server"],
                       "gaussians": s.stats()["num_gaussians"], "stream_lag_frames": lag["stream_lag_frames"],
                       "server_p50_ms": a, "server_p99_ms": b}
                out["phases"].append(row)
                print(f"round {r} {name:>12}: load {load:4.1f}  p50 {row['p50_ms']:6.1f}  p99 {row['p99_ms']:6.1f} ms  "
                      f"{row['throughput_per_s']:6.1f} q/s  CPU {row['server_cpu_ms']:5.2f} ms/q  batch "
                      f"{a.get('batch_queries')}/{b.get('batch_queries')}  wait {a.get('batch_wait')}/{b.get('batch_wait')}"
                      f"  fill {a.get('batch_fill', '-')}/{b.get('batch_fill', '-')}  score {a.get('score_select')}/"
                      f"{b.get('score_select')}  lag {row['stream_lag_frames']}", flush=True)
    summary = {}
    for name in out["variants"]:
        rows = [x for x in out["phases"] if x["variant"] == name]
        summary[name] = {k: statistics.median(x[k] for x in rows)
                         for k in ("p50_ms", "p99_ms", "throughput_per_s", "server_cpu_ms")}
        print(f"median {name:>12}: " + ", ".join(f"{k} {v:g}" for k, v in summary[name].items()), flush=True)
    out["median"] = summary
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
