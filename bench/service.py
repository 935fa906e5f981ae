"""Service benchmark: gRPC ingest throughput and REST query latency.

    python bench/service.py --json bench-service.json [--frames 300] [--mapped-frames 60] [--clients 16]

- ``ingest_fps_noop``: 640x480 RGB-D frames (7-Scenes JPEG + 16-bit PNG as stored, or synthetic raw
  frames when the data is absent: ``ingest_frames`` says which; raw frames skip decoding and are
  ~1.5x faster) through gRPC -> decode -> validate -> session queue -> no-op mapper.
- ``ingest_fps``: the same with the real OnlineMapper (supplied perception, CPU unless --device).
- ``query_p50_ms`` / ``query_p99_ms``: POST /v1/sessions/{id}/query (one embedding, top_k=10, 3 region
  boxes) from ``--clients`` concurrent HTTP clients on a session of ~``--gaussians`` Gaussians, built
  through the public API by streaming synthetic far-apart keyframes. ``query_rows_scored_fraction``:
  the Gaussians a batch scored (the server's entry index skips the rest; ``--no-query-index``: all).
Targets: ingest_fps_noop >= 200, query_p99_ms <= 100 (on the service machine, not a loaded dev box).
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import os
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
from embodiedsplat_client import Client, encode_frame, iter_dataset, pb
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.settings import Settings

from embodiedsplat.datasets import default_data_root


KERNEL_CACHE = Path(tempfile.gettempdir()) / "embodiedsplat-bench-cache"
"""One kernel cache for every benchmark server process (each has its own temporary data dir, whose
default cache would be empty: every start would compile the kernels again in its warm-up)."""


def _settings(tmp, **kw) -> Settings:
    return Settings(**{"grpc_host": "127.0.0.1", "grpc_port": 0, "http_host": "127.0.0.1", "http_port": 0,
                       "data_dir": tmp, "perception": "supplied", "log_level": "warning", "restore": False,
                       "snapshot_on_shutdown": False, "queue_size": 32, "cache_dir": KERNEL_CACHE} | kw)


class ServerProcess:
    """``python -m embodiedsplat_server`` in its own process on free loopback ports (bounded start and stop).

    The benchmark's client threads then do not share the server's GIL. Same attributes as
    :class:`ServiceThread` (``grpc_target``, ``http_url``); the process is always terminated on exit.
    """

    def __init__(self, settings: Settings, start_timeout_s: float = 120.0):
        self.settings = settings
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen | None = None

    @staticmethod
    def _free_port() -> int:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.bind(("127.0.0.1", 0))
            return sock.getsockname()[1]

    def _argv(self) -> list[str]:
        s = self.settings
        argv = [sys.executable, "-m", "embodiedsplat_server"]
        for name, info in Settings.model_fields.items():
            value = getattr(s, name)
            if value == info.get_default(call_default_factory=True) and name not in ("grpc_port", "http_port"):
                continue
            flag = "--" + name.replace("_", "-")
            if isinstance(value, bool):
                argv.append(flag if value else "--no-" + flag[2:])
            elif isinstance(value, list):
                argv += [flag, ",".join(value)]
            else:
                argv += [flag, str(value)]
        return argv

    def __enter__(self) -> ServerProcess:
        for _ in range(3):  # a port found free can be taken before the server binds it: retry
            self.settings = self.settings.model_copy(update={"grpc_port": self._free_port(),
                                                             "http_port": self._free_port()})
            self.proc = subprocess.Popen(self._argv(), env=os.environ.copy(), stdout=subprocess.DEVNULL)
            if self._wait_ready():
                return self
            self._terminate()
        raise RuntimeError("the benchmark server did not become ready (see its stderr above)")

    def _wait_ready(self) -> bool:
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                return False
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(self.http_url + "/readyz", timeout=2).status_code == 200:
                    return True
            time.sleep(0.2)
        return False

    def _terminate(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()  # SIGTERM: graceful drain (no snapshots: the bench disables them)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)

    def __exit__(self, *exc) -> None:
        self._terminate()

    def cpu_seconds(self) -> float:
        """User + system CPU time of the server process so far (Linux /proc; NaN elsewhere)."""
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            return float("nan")

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.settings.grpc_port}"

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.settings.http_port}"


def _server(tmp, in_process: bool, **kw):
    settings = _settings(tmp, **kw)
    return ServiceThread(settings) if in_process else ServerProcess(settings)


def frame_source() -> str:
    """What ``_frames`` sends: the 7-Scenes sample as stored, else synthetic raw frames (no decoding:
    a much lighter ingest path, so its figures are not comparable)."""
    root = default_data_root() / "7scenes-redkitchen"
    return (f"7-Scenes JPEG + 16-bit PNG as stored ({root})" if (root / "frame-000000.color.jpg").exists()
            else "synthetic raw RGB8 + uint16 (7-Scenes not found: set EMBODIEDSPLAT_DATA)")


def _frames(n: int) -> list[pb.Frame]:
    root = default_data_root() / "7scenes-redkitchen"
    if (root / "frame-000000.color.jpg").exists():
        base = list(iter_dataset(root, limit=min(n, 1000)))
    else:  # synthetic raw frames of the same size
        rng = np.random.default_rng(0)
        base = [encode_frame(pose=np.eye(4), intrinsics=(585, 585, 320, 240),
                             color=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                             depth=np.full((480, 640), 1500, np.uint16)) for _ in range(10)]
    out = []
    for i in range(n):
        f = pb.Frame()
        f.CopyFrom(base[i % len(base)])
        f.seq = i
        out.append(f)
    return out


def _with_perception(frames, dim=16):
    ids = np.zeros((480, 640), np.int32)
    ids[:, 320:] = 1
    ids[240:] += 2
    for f in frames:
        feats = np.eye(dim, dtype=np.float32)[[(f.seq // 20 + k) % dim for k in range(4)]]
        f.perception.CopyFrom(pb.SuppliedPerception(instance_ids=ids.tobytes(), features=feats.tobytes(),
                                                    num_instances=4, dim=dim, embedding_space="bench"))
    return frames


def ingest_fps(frames, in_process: bool = False, **kw) -> float:
    with tempfile.TemporaryDirectory() as tmp, _server(tmp, in_process, **kw) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session()
        s.stream(frames[:2])                          # warm-up (first keyframe, lazy init)
        rest = frames[2:]
        t = time.perf_counter()
        result = s.stream(rest, max_in_flight=256)
        dt = time.perf_counter() - t
        assert len(result.acks) == len(rest) and not result.rejected, result.rejected[:1]
        return len(rest) / dt


def big_map_frames(target: int, dim: int, rng) -> list[pb.Frame]:
    """Far-apart 640x480 keyframes (no fusion between them): ~76.8k Gaussians each at stride 2."""
    n = max(1, int(np.ceil(target / (320 * 240))))
    frames = []
    yy, xx = np.mgrid[0:480, 0:640]
    ids = ((yy // 120) * 4 + xx // 160).astype(np.int32)            # 16 instances per frame
    depth = (1500 + 300 * np.sin(xx / 40.0) * np.cos(yy / 50.0)).astype(np.uint16)
    for i in range(n):
        pose = np.eye(4)
        pose[0, 3] = 50.0 * i
        feats = rng.standard_normal((16, dim)).astype(np.float32)
        rgb = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
        frames.append(encode_frame(seq=i, pose=pose, intrinsics=(585, 585, 320, 240), color=rgb, depth=depth,
                                   instance_ids=ids, instance_features=feats, embedding_space="bench"))
    return frames


def query_latency(gaussians: int, clients: int, requests: int, dim: int, device: str,
                  in_process: bool = False, query_index: bool = True) -> dict:
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp, \
            _server(tmp, in_process, device=device, query_index=query_index) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session()
        s.stream(big_map_frames(gaussians, dim, rng), max_in_flight=4)
        m = s.stats()["num_gaussians"]
        lat: list[float] = []
        server: dict[str, list[float]] = {}
        lock = threading.Lock()
        queries = rng.standard_normal((clients * requests, dim)).astype(np.float32)

        # bodies encoded before the clock starts, as a load generator does: the client threads share
        # the machine's cores with the server
        bodies = [json.dumps({"embedding": e.tolist(), "top_k": 10, "boxes": 3}).encode() for e in queries]
        headers = {"content-type": "application/json"}

        path = f"/v1/sessions/{s.id}/query"
        host, port = svc.http_url.rsplit("/", 1)[1].split(":")

        def worker(k):
            # a light load generator: one keep-alive http.client connection per thread (headers and
            # the bytes body go out in one send), so the client side costs little of the shared CPU
            h = http.client.HTTPConnection(host, int(port), timeout=120)
            h.connect()
            h.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            try:
                for j in range(requests):
                    t = time.perf_counter()
                    h.request("POST", path, body=bodies[k * requests + j], headers=headers)
                    r = h.getresponse()
                    data = r.read()
                    ms = (time.perf_counter() - t) * 1e3
                    if r.status != 200:
                        raise RuntimeError(f"query failed: HTTP {r.status}: {data[:300]!r}")
                    answer = json.loads(data)
                    with lock:
                        lat.append(ms)
                        for stage, v in ({"total": answer["query_ms"]} | answer.get("timings_ms", {})).items():
                            server.setdefault(stage, []).append(v)
            finally:
                h.close()

        for e in queries[:2]:   # warm-up: the server builds its entry index at the 2nd batch on a map
            s.query(embedding=e.tolist())
        threads = [threading.Thread(target=worker, args=(k,)) for k in range(clients)]
        server_cpu = getattr(svc, "cpu_seconds", lambda: float("nan"))
        wall, cpu_client, cpu_server = time.perf_counter(), time.process_time(), server_cpu()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - wall
        cpu_client, cpu_server = time.process_time() - cpu_client, server_cpu() - cpu_server
        lat.sort()
        scored = server.pop("rows_scored", [m])
        out = {"query_gaussians": m, "query_clients": clients, "query_requests": len(lat), "query_index": query_index,
               "query_rows_scored_fraction": round(statistics.median(scored) / max(m, 1), 4),
               "query_load_generator": "http.client keep-alive, one connection per client thread",
               "query_p50_ms": statistics.median(lat), "query_p99_ms": _p99(lat)}
        n = max(1, len(lat))
        out |= {"query_throughput_per_s": round(n / wall, 1),
                "query_cpu_ms_per_request": {"server": round(cpu_server * 1e3 / n, 2),
                                             "client": round(cpu_client * 1e3 / n, 2)}}
        # server-side view of the same requests: total handler time and its stages (median per request)
        out["query_server_p50_ms"] = {k: round(statistics.median(v), 2) for k, v in server.items()}
        return out


def _p99(sorted_values: list[float]) -> float:
    return sorted_values[min(len(sorted_values) - 1, int(0.99 * len(sorted_values)))]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--frames", type=int, default=600, help="frames for the no-op ingest runs")
    p.add_argument("--mapped-frames", type=int, default=300, help="frames for the real-mapper ingest run")
    p.add_argument("--gaussians", type=int, default=1_000_000)
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--requests", type=int, default=10, help="queries per client")
    p.add_argument("--dim", type=int, default=512)
    p.add_argument("--device", default="cpu")
    p.add_argument("--in-process", action="store_true",
                   help="run the server in this process (old behaviour; its GIL is shared with the client threads)")
    p.add_argument("--skip-ingest", action="store_true", help="only the query-latency phase")
    p.add_argument("--skip-query", action="store_true", help="only the ingest phases")
    p.add_argument("--no-query-index", action="store_true",
                   help="server with --no-query-index: every Gaussian scored (the answers are the same)")
    args = p.parse_args(argv)
    out = {"device": args.device, "server": "in-process" if args.in_process else "subprocess"}
    if not args.skip_ingest:
        out["ingest_frames"] = frame_source()
        print(f"ingest frames: {out['ingest_frames']}", flush=True)
        frames = _frames(args.frames)
        # before / after interleaved in one run: every frame decoded (the old path), then keyframes only
        out["ingest_fps_noop_decode_all"] = ingest_fps(frames, args.in_process, mapper="noop-decode-all")
        print(f"ingest_fps_noop_decode_all {out['ingest_fps_noop_decode_all']:.1f}", flush=True)
        out["ingest_fps_noop"] = ingest_fps(frames, args.in_process, mapper="noop")
        print(f"ingest_fps_noop {out['ingest_fps_noop']:.1f} (the keyframe test on the pose, only keyframes decoded)",
              flush=True)
        out["ingest_fps_mapped"] = out["ingest_fps"] = ingest_fps(
            _with_perception(_frames(args.mapped_frames)), args.in_process, device=args.device)
        print(f"ingest_fps_mapped {out['ingest_fps_mapped']:.1f}", flush=True)
    if args.skip_query:
        if args.json:
            args.json.write_text(json.dumps(out, indent=2))
        return 0
    out |= query_latency(args.gaussians, args.clients, args.requests, args.dim, args.device, args.in_process,
                         query_index=not args.no_query_index)
    print(f"query on {out['query_gaussians']} Gaussians: p50 {out['query_p50_ms']:.1f} ms, "
          f"p99 {out['query_p99_ms']:.1f} ms, {out['query_throughput_per_s']} queries/s, rows scored "
          f"{out['query_rows_scored_fraction']:.1%} (index {'on' if out['query_index'] else 'off'}), CPU ms per query "
          f"{out['query_cpu_ms_per_request']}; server stages (p50 ms) {out['query_server_p50_ms']}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
