"""Service benchmark: gRPC ingest throughput and REST query latency (plain and text, under a concurrent stream).

    python bench/service.py --json bench-service.json [--frames 600] [--mapped-frames 300] [--clients 16]
        [--skip-ingest] [--skip-query] [--skip-realistic] [--skip-text] [--passes 2] [--stream-fps 30]
        [--text-vocabulary on|off|both] [--profile DIR]
        [--server-setting NAME=VALUE ...]

- ``ingest_fps_noop_decode_all``: 640x480 RGB-D frames (7-Scenes JPEG + 16-bit PNG as stored, or
  synthetic raw frames when the data is absent: ``ingest_frames`` says which; raw frames skip decoding)
  through gRPC -> decode -> validate -> session queue -> a no-op mapper (``--mapper noop-decode-all``).
- ``ingest_fps_noop``: the same frames right after, with the keyframe test on the header's pose: only
  keyframes are decoded (``--mapper noop``).
- ``ingest_fps_mapped`` (also ``ingest_fps``): the real OnlineMapper (supplied perception, CPU unless --device),
  the instance ids encoded by the client as ``encode_frame`` does (``--ids-encoding``, default "auto": a PNG);
  ``ingest_mapped_wire``: the encoding, the mean message size and the client's encode time per frame (spent
  before the timed stream, not in ``ingest_cpu_ms_per_frame``).
- ``query_p50_ms`` / ``query_p99_ms``: POST /v1/sessions/{id}/query (one embedding, top_k=10, 3 region
  boxes) from ``--clients`` concurrent HTTP clients on the *far-apart* map: ~``--gaussians`` Gaussians from
  synthetic keyframes 50 m apart (nothing fuses; kept as a named variant). ``query_rows_scored_fraction``:
  the Gaussians a batch scored (the server's entry index skips the rest; ``--no-query-index``: all).
- ``query_p99_ms_realistic`` / ``query_p99_ms_realistic_no_index`` (``realistic``): the same queries,
  near the map's own features, on the 7-Scenes stream replayed ``--passes`` times (copies of the kitchen
  20 m apart, fused multi-slot caches; 1.39M Gaussians at 2) while a second client streams another copy
  into the session at ``--stream-fps``; index on, then off.
- ``text_query_p99_ms`` / ``stream_lag_frames`` (``text_queries``): text queries from a 50-prompt
  vocabulary while one client streams the 7-Scenes sample at ``--stream-fps`` with the server's default
  perception; ``stream_lag_frames``: frames sent and not yet answered when the queries end;
  ``text_query_p99_ms_cached``: the p99 of the requests whose prompt the server had cached (the others ran
  the text encoder: ``requests_embed_encoded``; answered from the server's answer cache, without a search:
  ``requests_answer_cached``). The server starts with the 50 prompts as ``--text-vocabulary``
  (encoded before ready); ``--text-vocabulary both`` runs the row without it first (keys ``*_no_vocabulary``). ``ingest_cpu_ms_per_frame``: CPU per frame, server / client.
- ``profile`` (in a ``realistic`` / ``text_queries`` row, with ``--profile DIR``): where the server's CPU went
  during the query phase, from a py-spy recording (raw stacks kept in DIR): ``percent_by_bucket`` of the
  samples (score kernel, query view refresh, fusion, perception, HTTP server, ...), ``percent_of_cpu_samples``
  (the same without the threads py-spy saw blocked in a wait) and the top leaf functions.
Targets (docs/performance.md, issue 15): ingest_fps_noop >= 400, ingest_fps_mapped >= 300,
query_p99_ms_realistic <= 50, text_query_p99_ms <= 100 with a stream that keeps up.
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
from embodiedsplat_client.wire import IDS_ENCODINGS, encode_features, encode_instance_ids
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


SERVER_SETTINGS: dict = {}
"""Server settings of every row (``--server-setting NAME=VALUE``), e.g. ``query_snapshot=false`` for the
query path before the query view."""


PROFILE_DIR: Path | None = None
"""``--profile DIR``: a py-spy recording of the server during each query phase goes there (raw stacks), and its
summary (:func:`_spy_summary`) into the row's ``profile`` key."""

SPY_WAIT = "waiting (condition / event / select: no CPU)"
SPY_BUCKETS = (   # (bucket, substring of a stack frame "function (file:line)"), matched from the leaf up
    (SPY_WAIT, "Condition.wait"), (SPY_WAIT, "Event.wait"), (SPY_WAIT, "Selector.select"), (SPY_WAIT, "Queue.get"),
    ("score kernel", "kernels.py"), ("entry table (eq. 7)", "entry_similarity"), ("score kernel", "_nb_select"),
    ("top-k select / rank", "search/select.py"), ("query search (other)", "search/topk.py"),
    ("query view refresh", "query_view.py"), ("region boxes", "boxes.py"),
    ("perception", "/perception/"), ("fusion / mapping (add_frame)", "mapper.py"),
    ("fusion / mapping (add_frame)", "fusion"), ("fusion / mapping (add_frame)", "gaussians"),
    ("frame decode", "codec.py"), ("frame log", "framelog.py"), ("gRPC ingest", "grpc"),
    ("REST query handler", "rest.py"), ("REST query handler", "batching.py"), ("REST query handler", "embeddings.py"),
    ("HTTP server (uvicorn / starlette / anyio)", "uvicorn"), ("HTTP server (uvicorn / starlette / anyio)", "starlette"),
    ("HTTP server (uvicorn / starlette / anyio)", "anyio"), ("HTTP server (uvicorn / starlette / anyio)", "h11"),
    ("HTTP server (uvicorn / starlette / anyio)", "fastapi"), ("session worker (other)", "sessions.py"),
    ("event loop (asyncio)", "asyncio"),
)


@contextlib.contextmanager
def _spy(svc, name: str, out: dict):
    """py-spy (the venv's; ``pip install py-spy``) records the server process while the block runs, if
    ``--profile`` is set and the server is a subprocess; ``out["profile"]`` gets :func:`_spy_summary`."""
    spy_bin = Path(sys.executable).with_name("py-spy")
    proc = getattr(svc, "proc", None)
    if PROFILE_DIR is None or proc is None or not spy_bin.exists():
        yield
        return
    PROFILE_DIR.mkdir(parents=True, exist_ok=True)
    raw = PROFILE_DIR / f"{name}.txt"
    spy = subprocess.Popen([str(spy_bin), "record", "-p", str(proc.pid), "-r", "100", "-f", "raw", "-o", str(raw),
                            "--nonblocking"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    try:
        yield
    finally:
        spy.send_signal(2)
        try:
            spy.wait(60)
        except subprocess.TimeoutExpired:
            spy.kill()
        if raw.exists():
            out["profile"] = _spy_summary(raw.read_text())


def _spy_summary(raw: str) -> dict:
    """Share of the server's non-idle samples by bucket (:data:`SPY_BUCKETS`, the leaf-most match) and the top
    leaf functions, from py-spy's raw (collapsed) stacks."""
    buckets: dict[str, int] = {}
    leaves: dict[str, int] = {}
    total = 0
    for line in raw.splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        n = int(count)
        frames = stack.split(";")
        total += n
        leaves[frames[-1]] = leaves.get(frames[-1], 0) + n
        bucket = next((b for f in reversed(frames) for b, mark in SPY_BUCKETS if mark in f), "other")
        buckets[bucket] = buckets.get(bucket, 0) + n
    pct = {k: round(100 * v / max(total, 1), 1) for k, v in sorted(buckets.items(), key=lambda kv: -kv[1])}
    top = {k: round(100 * v / max(total, 1), 1) for k, v in sorted(leaves.items(), key=lambda kv: -kv[1])[:12]}
    busy = total - buckets.get(SPY_WAIT, 0)   # py-spy counts some blocked threads as active: left out here
    cpu = {k: round(100 * v / max(busy, 1), 1) for k, v in sorted(buckets.items(), key=lambda kv: -kv[1]) if k != SPY_WAIT}
    return {"samples": total, "percent_by_bucket": pct, "percent_of_cpu_samples": cpu, "top_leaf_percent": top}


def _server(tmp, in_process: bool, **kw):
    settings = _settings(tmp, **(kw | SERVER_SETTINGS))
    return ServiceThread(settings) if in_process else ServerProcess(settings, start_timeout_s=600.0)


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


def _with_perception(frames, dim=16, ids_encoding="auto", out: dict | None = None):
    """Supplied perception (image quadrants as 4 instances) on every frame, encoded per frame as
    ``encode_frame`` does (``wire.encode_instance_ids`` with ``ids_encoding``); ``out`` gets the client's
    encode time per frame (ms: a cost the user's process pays, outside the timed stream) and the mean
    message size."""
    ids = np.zeros((480, 640), np.int32)
    ids[:, 320:] = 1
    ids[240:] += 2
    spent = 0.0
    for f in frames:
        feats = np.eye(dim, dtype=np.float32)[[(f.seq // 20 + k) % dim for k in range(4)]]
        t = time.perf_counter()
        ids_data, ids_enc = encode_instance_ids(ids, ids_encoding)
        feats_data, feats_enc = encode_features(feats)
        f.perception.CopyFrom(pb.SuppliedPerception(
            instance_ids=ids_data, instance_ids_encoding=ids_enc, features=feats_data, features_encoding=feats_enc,
            num_instances=4, dim=dim, embedding_space="bench"))
        spent += time.perf_counter() - t
    if out is not None and frames:
        out |= {"ids_encoding": ids_encoding, "ids_wire_encoding": pb.SuppliedPerception.InstanceIdsEncoding.Name(ids_enc),
                "client_encode_ms_per_frame": round(spent * 1e3 / len(frames), 3),
                "frame_bytes": round(sum(f.ByteSize() for f in frames) / len(frames))}
    return frames


def ingest_fps(frames, in_process: bool = False, cpu: dict | None = None, **kw) -> float:
    """Frames per second through gRPC into one session; ``cpu`` (when given) gets the CPU ms per frame of the
    server process and of this (client) process: a figure that the machine's other load moves far less."""
    with tempfile.TemporaryDirectory() as tmp, _server(tmp, in_process, **kw) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session()
        s.stream(frames[:2])                          # warm-up (first keyframe, lazy init)
        rest = frames[2:]
        server_cpu = getattr(svc, "cpu_seconds", lambda: float("nan"))
        t, c0, s0 = time.perf_counter(), time.process_time(), server_cpu()
        result = s.stream(rest, max_in_flight=256)
        dt = time.perf_counter() - t
        if cpu is not None:
            n = max(1, len(rest))
            cpu |= {"server": round((server_cpu() - s0) * 1e3 / n, 3),
                    "client": round((time.process_time() - c0) * 1e3 / n, 3)}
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
        queries = rng.standard_normal((clients * requests, dim)).astype(np.float32)

        # bodies encoded before the clock starts, as a load generator does: the client threads share
        # the machine's cores with the server
        bodies = [json.dumps({"embedding": e.tolist(), "top_k": 10, "boxes": 3}).encode() for e in queries]
        for e in queries[:2]:   # warm-up: the server builds its entry index at the 2nd batch on a map
            s.query(embedding=e.tolist())
        out = {"query_gaussians": m, "query_clients": clients, "query_index": query_index,
               "query_load_generator": "http.client keep-alive, one connection per client thread"}
        res = run_queries(svc, s.id, bodies, clients, requests)
        out |= {"query_requests": res["requests"], "query_p50_ms": res["p50_ms"], "query_p99_ms": res["p99_ms"],
                "query_throughput_per_s": res["throughput_per_s"], "query_cpu_ms_per_request": res["cpu_ms_per_request"],
                "query_rows_scored_fraction": round(res["rows_scored_median"] / max(m, 1), 4)}
        # server-side view of the same requests: total handler time and its stages (median per request)
        out["query_server_p50_ms"] = res["server_p50_ms"]
        return out


def run_queries(svc, sid: str, bodies: list[bytes], clients: int, requests: int, route: str = "query") -> dict:
    """``clients`` threads, each POSTing ``requests`` of ``bodies`` to /v1/sessions/{sid}/{route} in a closed
    loop. Client-side latency (p50 / p99), throughput, CPU per request (server and this process) and the
    server's stage times (median per request)."""
    lat: list[float] = []
    embed_ms: list[tuple[float, float]] = []   # (server's embed stage, latency) per request
    server: dict[str, list[float]] = {}
    lock = threading.Lock()
    headers = {"content-type": "application/json"}
    path = f"/v1/sessions/{sid}/{route}"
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
                h.request("POST", path, body=bodies[(k * requests + j) % len(bodies)], headers=headers)
                r = h.getresponse()
                data = r.read()
                ms = (time.perf_counter() - t) * 1e3
                if r.status != 200:
                    raise RuntimeError(f"query failed: HTTP {r.status}: {data[:300]!r}")
                answer = json.loads(data)
                with lock:
                    lat.append(ms)
                    embed_ms.append((answer.get("timings_ms", {}).get("embed", 0.0), ms))
                    for stage, v in ({"total": answer["query_ms"]} | answer.get("timings_ms", {})).items():
                        server.setdefault(stage, []).append(v)
        finally:
            h.close()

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
    n = max(1, len(lat))
    scored = server.pop("rows_scored", [float("nan")])
    # requests whose text embedding was cached (the embed stage under 1 ms) vs encoded for them
    hits = sorted(ms for e, ms in embed_ms if e < 1.0)
    return {"p99_ms_embed_cached": _p99(hits) if hits else None, "requests_embed_encoded": len(embed_ms) - len(hits),
            "requests_answer_cached": int(sum(server.get("answer_cached", []))),   # answered without a search
            "requests": len(lat), "p50_ms": statistics.median(lat), "p99_ms": _p99(lat),
            "throughput_per_s": round(n / wall, 1), "wall_s": round(wall, 2),
            "cpu_ms_per_request": {"server": round(cpu_server * 1e3 / n, 2), "client": round(cpu_client * 1e3 / n, 2)},
            "rows_scored_median": statistics.median(scored),
            "server_p50_ms": {k: round(statistics.median(v), 2) for k, v in server.items()},
            "server_p99_ms": {k: round(_p99(sorted(v)), 2) for k, v in server.items()}}


def _kitchen_root() -> Path | None:
    root = default_data_root() / "7scenes-redkitchen"
    return root if (root / "frame-000000.color.jpg").exists() else None


def kitchen_replay(passes: range, dim: int, rng, offset_m: float = 20.0, start_seq: int = 0,
                   features: list | None = None, perception: bool = True, limit: int | None = None):
    """The 7-Scenes stream as stored, replayed once per pass in ``passes``, pass p moved by p x ``offset_m``
    along x: copies of the kitchen side by side, each fused as a real scan is (multi-slot caches), none
    fused with another. Synthetic supplied perception (``perception``) on the frames the keyframe test
    will take (the others are never decoded): 80x80-px blocks as instances (48 per frame) with random
    unit ``dim``-d features, as bench/fusion.py; the features sent go to ``features`` (query targets)."""
    import torch

    from embodiedsplat import MapConfig
    from embodiedsplat.keyframes import KeyframeSelector

    root = _kitchen_root()
    if root is None:
        raise SystemExit("the realistic map needs the 7-Scenes sample (set EMBODIEDSPLAT_DATA)")
    cfg = MapConfig()
    sel = KeyframeSelector(cfg.keyframe_distance, cfg.warmup_frames)   # the server's test, run ahead
    yy, xx = np.mgrid[0:480, 0:640]
    ids = ((yy // 80) * 8 + xx // 80).astype(np.int32)
    seq = start_seq
    for p in passes:
        for msg in iter_dataset(root, limit=limit):
            pose = np.asarray(msg.pose, dtype=np.float64).reshape(4, 4)
            pose[0, 3] += p * offset_m
            del msg.pose[:]
            msg.pose.extend(pose.reshape(-1).tolist())
            key = sel.is_keyframe(torch.from_numpy(pose))
            sel.commit(torch.from_numpy(pose), key)
            if key and perception:
                feats = rng.standard_normal((48, dim)).astype(np.float32)
                feats /= np.linalg.norm(feats, axis=1, keepdims=True)
                if features is not None:
                    features.extend(feats[:4])
                msg.perception.CopyFrom(pb.SuppliedPerception(instance_ids=ids.tobytes(), features=feats.tobytes(),
                                                              num_instances=48, dim=dim, embedding_space="bench"))
            msg.seq = seq
            seq += 1
            yield msg


class PacedStream(threading.Thread):
    """A second client streaming ``frames`` into session ``sid`` at ``fps`` (a camera in real time) until
    the frames run out or :meth:`stop`. ``lag``: frames sent and not answered yet, sampled every 0.5 s."""

    def __init__(self, svc, sid: str, frames, fps: float):
        super().__init__(daemon=True)
        self.svc, self.sid, self.frames, self.fps = svc, sid, frames, fps
        self.sent = self.acked = self.rejected = 0
        self.lag: list[int] = []
        self.error: BaseException | None = None
        self._halt = threading.Event()

    def _paced(self):
        t0 = time.perf_counter()
        for i, f in enumerate(self.frames):
            if self._halt.is_set():
                self._on_halt(f)
                return
            delay = t0 + i / self.fps - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            self.sent += 1
            yield f

    def _on_halt(self, frame) -> None:
        """The frame the stream stopped before, never sent (a subclass may keep it for a later stream)."""

    def _on_ack(self, ack) -> None:
        self.acked += 1
        self.rejected += ack.status == pb.FrameAck.STATUS_REJECTED

    def run(self) -> None:
        sampler = threading.Thread(target=self._sample, daemon=True)
        sampler.start()
        try:
            with Client(self.svc.grpc_target, self.svc.http_url) as c:
                c.session(self.sid).stream(self._paced(), max_in_flight=64, on_ack=self._on_ack)
        except BaseException as exc:  # noqa: BLE001 - reported by the benchmark
            self.error = exc

    def _sample(self) -> None:
        while not self._halt.wait(0.5):
            self.lag.append(self.sent - self.acked)

    def stop(self) -> dict:
        self._halt.set()
        self.join(120)
        return {"stream_fps": self.fps, "stream_frames_sent": self.sent, "stream_frames_acked": self.acked,
                "stream_rejected": self.rejected, "stream_lag_frames": self.lag[-1] if self.lag else 0,
                "stream_lag_frames_max": max(self.lag, default=0), "stream_lag_samples": self.lag[-20:],
                "stream_error": repr(self.error) if self.error else None}


def realistic_query_latency(clients: int, requests: int, dim: int, device: str, passes: int, query_index: bool,
                            stream_fps: float, in_process: bool = False) -> dict:
    """p50 / p99 of /query on the replayed-kitchen map (``passes`` copies, >= 1M Gaussians at 2) while a
    second client streams another copy of the kitchen into the same session at ``stream_fps``."""
    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as tmp, \
            _server(tmp, in_process, device=device, query_index=query_index) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session()
        features: list = []
        t = time.perf_counter()
        built = s.stream(kitchen_replay(range(passes), dim, rng, features=features), max_in_flight=16)
        build_s = time.perf_counter() - t
        assert not built.rejected, built.rejected[:1]
        st = s.stats()
        m, k = st["num_gaussians"], st["codebook_size"]
        live = st.get("map", {}).get("memory", {})
        # queries near the map's own instance features (real matches), each a fresh vector
        targets = np.asarray(features)
        pick = targets[rng.integers(0, len(targets), clients * requests)]
        q = pick + 0.5 * rng.standard_normal(pick.shape).astype(np.float32) / np.sqrt(dim)
        bodies = [json.dumps({"embedding": e.tolist(), "top_k": 10, "boxes": 3}).encode() for e in q]
        for e in q[:2]:   # warm-up: the entry index is built at the 2nd batch on an unchanged map
            s.query(embedding=e.tolist())
        stream = PacedStream(svc, s.id, kitchen_replay(range(passes, passes + 1), dim, rng,
                                                       start_seq=len(built.acks)), stream_fps)
        stream.start()
        time.sleep(1.0)   # the stream is running before the clock starts
        prof: dict = {}
        with _spy(svc, f"realistic_{'index' if query_index else 'no_index'}", prof):
            res = run_queries(svc, s.id, bodies, clients, requests)
        st_end = s.stats()
        out = stream.stop() | prof
        return {"map": f"7-Scenes replayed x{passes}, {passes} kitchens 20 m apart (fused multi-slot caches)",
                "gaussians_start": m, "gaussians_end": st_end["num_gaussians"], "codebook_size": k,
                "build_s": round(build_s, 1), "build_frames": len(built.acks), "query_index": query_index,
                "semantic_mb": round(live.get("semantic_bytes", 0) / 1e6, 1) if live else None,
                "query_view_mb": round(st_end.get("query_view_bytes", 0) / 1e6, 1),
                "query_view_refreshes": st_end.get("query_view_refreshes"),
                "rows_scored_fraction": round(res["rows_scored_median"] / max(m, 1), 4)} | res | out


VOCABULARY = [
    "chair", "table", "sofa", "bed", "lamp", "door", "window", "shelf", "cabinet", "desk", "sink", "toilet",
    "bathtub", "refrigerator", "oven", "microwave", "stove", "kettle", "mug", "cup", "bottle", "plate", "bowl",
    "knife", "fork", "spoon", "pan", "pot", "toaster", "coffee machine", "dishwasher", "towel", "curtain",
    "pillow", "blanket", "television", "monitor", "keyboard", "computer mouse", "laptop", "phone", "book",
    "clock", "plant", "vase", "picture frame", "mirror", "trash can", "box", "bag",
]
"""The 50-prompt vocabulary of the text-query load row (indoor objects, as a web tool would ask)."""


def text_query_load(clients: int, requests: int, device: str, stream_fps: float, warm_frames: int,
                    perception: str = "conse", in_process: bool = False, vocabulary: bool = True) -> dict:
    """REST text queries (a prompt of :data:`VOCABULARY` each) from ``clients`` while one client streams
    the 7-Scenes sample at ``stream_fps`` with the server's default perception (run on its keyframes).
    ``vocabulary``: the server is started with ``--text-vocabulary`` (the 50 prompts encoded before ready)."""
    root = _kitchen_root()
    if root is None:
        raise SystemExit("the text-query row needs the 7-Scenes sample (set EMBODIEDSPLAT_DATA)")
    extra = {"text_vocabulary": list(VOCABULARY)} if vocabulary else {}
    with tempfile.TemporaryDirectory() as tmp, \
            _server(tmp, in_process, device=device, perception=perception, **extra) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session()
        warm = list(iter_dataset(root, limit=warm_frames))
        for i, f in enumerate(warm):
            f.seq = i
        t = time.perf_counter()
        s.stream(warm, max_in_flight=8)   # a map to query (perception on its keyframes)
        warm_fps = len(warm) / (time.perf_counter() - t)   # ingest alone, no queries: what the stream needs is 30
        m0 = s.stats()["num_gaussians"]
        s.query(text=VOCABULARY[0])
        rest = iter_dataset(root, start=warm_frames)

        def numbered():
            for i, f in enumerate(rest, start=warm_frames):
                f.seq = i
                yield f

        stream = PacedStream(svc, s.id, numbered(), stream_fps)
        stream.start()
        time.sleep(1.0)
        bodies = [json.dumps({"text": VOCABULARY[i % len(VOCABULARY)], "top_k": 10, "boxes": 3}).encode()
                  for i in range(clients * requests)]
        prof: dict = {}
        with _spy(svc, f"text_{'vocabulary' if vocabulary else 'no_vocabulary'}", prof):
            res = run_queries(svc, s.id, bodies, clients, requests)
        m1 = s.stats()["num_gaussians"]
        out = stream.stop() | prof
        return {"perception": perception, "vocabulary": len(VOCABULARY), "vocabulary_at_start": vocabulary,
                "gaussians_start": m0,
                "gaussians_end": m1, "warm_frames": warm_frames,
                "warm_ingest_fps": round(warm_fps, 1)} | res | out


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
    p.add_argument("--skip-ingest", action="store_true", help="no ingest phases")
    p.add_argument("--ids-encoding", choices=IDS_ENCODINGS, default="auto",
                   help="mapped ingest row: how the client encodes the supplied instance ids (default: encode_frame's)")
    p.add_argument("--skip-query", action="store_true", help="no query phase on the far-apart map (the old map)")
    p.add_argument("--skip-realistic", action="store_true", help="no query phase on the realistic map")
    p.add_argument("--skip-text", action="store_true", help="no text-query load row")
    p.add_argument("--passes", type=int, default=2, help="7-Scenes replays in the realistic map (2: ~1.4M Gaussians)")
    p.add_argument("--realistic-requests", type=int, default=40, help="queries per client on the realistic map")
    p.add_argument("--stream-fps", type=float, default=30.0, help="rate of the concurrent stream (frames/s)")
    p.add_argument("--text-requests", type=int, default=40, help="text queries per client")
    p.add_argument("--text-warm-frames", type=int, default=150, help="frames streamed before the text queries")
    p.add_argument("--text-perception", default="conse", help="server perception of the text row (default: the default)")
    p.add_argument("--text-vocabulary", choices=("on", "off", "both"), default="on",
                   help="text row: server started with --text-vocabulary (the 50 prompts), without, or both (off, then on)")
    p.add_argument("--no-query-index", action="store_true",
                   help="server with --no-query-index: every Gaussian scored (the answers are the same)")
    p.add_argument("--server-setting", action="append", default=[], metavar="NAME=VALUE",
                   help="a server setting for every row (repeatable), e.g. query_snapshot=false ingest_nice=0")
    p.add_argument("--profile", type=Path, default=None, metavar="DIR",
                   help="py-spy records the server during each query phase: raw stacks in DIR, a summary in the row's "
                   "'profile' key (pip install py-spy)")
    args = p.parse_args(argv)
    global PROFILE_DIR
    PROFILE_DIR = args.profile
    for item in args.server_setting:
        name, _, value = item.partition("=")
        if name not in Settings.model_fields:
            p.error(f"--server-setting {item!r}: no server setting {name!r}")
        SERVER_SETTINGS[name] = value
    Settings(**SERVER_SETTINGS)   # a bad value is refused here, not at the first server start
    out = {"device": args.device, "server": "in-process" if args.in_process else "subprocess",
           "server_settings": dict(SERVER_SETTINGS)}
    if hasattr(os, "getloadavg"):
        out["loadavg_1min_start"] = round(os.getloadavg()[0], 2)
    if not args.skip_ingest:
        out["ingest_frames"] = frame_source()
        print(f"ingest frames: {out['ingest_frames']}", flush=True)
        frames = _frames(args.frames)
        # before / after interleaved in one run: every frame decoded (the old path), then keyframes only
        cpu = out["ingest_cpu_ms_per_frame"] = {"noop_decode_all": {}, "noop": {}, "mapped": {}}
        out["ingest_fps_noop_decode_all"] = ingest_fps(frames, args.in_process, cpu["noop_decode_all"],
                                                       mapper="noop-decode-all")
        print(f"ingest_fps_noop_decode_all {out['ingest_fps_noop_decode_all']:.1f} (CPU ms/frame "
              f"{cpu['noop_decode_all']})", flush=True)
        out["ingest_fps_noop"] = ingest_fps(frames, args.in_process, cpu["noop"], mapper="noop")
        print(f"ingest_fps_noop {out['ingest_fps_noop']:.1f} (the keyframe test on the pose, only keyframes decoded; "
              f"CPU ms/frame {cpu['noop']})", flush=True)
        wire = out["ingest_mapped_wire"] = {}
        mapped = _with_perception(_frames(args.mapped_frames), ids_encoding=args.ids_encoding, out=wire)
        out["ingest_fps_mapped"] = out["ingest_fps"] = ingest_fps(mapped, args.in_process, cpu["mapped"],
                                                                  device=args.device)
        print(f"ingest_fps_mapped {out['ingest_fps_mapped']:.1f} (CPU ms/frame {cpu['mapped']}; instance ids "
              f"{wire['ids_wire_encoding']}, {wire['frame_bytes'] / 1e3:.1f} KB per frame, client encode "
              f"{wire['client_encode_ms_per_frame']} ms per frame before the stream)", flush=True)
    if not args.skip_query:
        out |= query_latency(args.gaussians, args.clients, args.requests, args.dim, args.device, args.in_process,
                             query_index=not args.no_query_index)
        print(f"[far-apart map] query on {out['query_gaussians']} Gaussians: p50 {out['query_p50_ms']:.1f} ms, "
              f"p99 {out['query_p99_ms']:.1f} ms, {out['query_throughput_per_s']} queries/s, rows scored "
              f"{out['query_rows_scored_fraction']:.1%} (index {'on' if out['query_index'] else 'off'}), CPU ms per "
              f"query {out['query_cpu_ms_per_request']}; server stages (p50 ms) {out['query_server_p50_ms']}",
              flush=True)
    if not args.skip_realistic:
        out["realistic"] = {}
        for index in (True, False):   # index on / off interleaved in one run
            r = realistic_query_latency(args.clients, args.realistic_requests, args.dim, args.device, args.passes,
                                        index, args.stream_fps, args.in_process)
            out["realistic"]["index" if index else "no_index"] = r
            print(f"[realistic map, index {'on' if index else 'off'}] {r['gaussians_start']} -> {r['gaussians_end']} "
                  f"Gaussians, K={r['codebook_size']}, rows scored {r['rows_scored_fraction']:.1%}: p50 "
                  f"{r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms, {r['throughput_per_s']} queries/s, CPU ms/query "
                  f"{r['cpu_ms_per_request']}, stream lag {r['stream_lag_frames']} (max {r['stream_lag_frames_max']})",
                  flush=True)
        out["query_p99_ms_realistic"] = out["realistic"]["index"]["p99_ms"]
        out["query_p99_ms_realistic_no_index"] = out["realistic"]["no_index"]["p99_ms"]
        out["query_p50_ms_realistic"] = out["realistic"]["index"]["p50_ms"]
        out["query_p50_ms_realistic_no_index"] = out["realistic"]["no_index"]["p50_ms"]
    if not args.skip_text:
        modes = {"on": [True], "off": [False], "both": [False, True]}[args.text_vocabulary]
        for vocab in modes:
            r = text_query_load(args.clients, args.text_requests, args.device, args.stream_fps, args.text_warm_frames,
                                args.text_perception, args.in_process, vocabulary=vocab)
            tail = "" if vocab or len(modes) == 1 else "_no_vocabulary"
            out["text_queries" + tail] = r
            out["text_query_p99_ms" + tail], out["text_query_p50_ms" + tail] = r["p99_ms"], r["p50_ms"]
            out["stream_lag_frames" + tail] = r["stream_lag_frames"]
            out["text_query_p99_ms_cached" + tail] = r["p99_ms_embed_cached"]   # only requests whose prompt was cached
            print(f"[text queries, {r['perception']} perception, vocabulary at start {'on' if vocab else 'off'}, stream at "
                  f"{args.stream_fps:g} fps] p50 {r['p50_ms']:.1f} ms, "
                  f"p99 {r['p99_ms']:.1f} ms (cached prompts only: {r['p99_ms_embed_cached']}; {r['requests_embed_encoded']} "
                  f"requests encoded their prompt), {r['throughput_per_s']} queries/s, stream lag {r['stream_lag_frames']} "
                  f"frames (max {r['stream_lag_frames_max']}, {r['stream_frames_acked']}/{r['stream_frames_sent']} acked), "
                  f"server stages (p50 ms) {r['server_p50_ms']}", flush=True)
    if hasattr(os, "getloadavg"):
        out["loadavg_1min_end"] = round(os.getloadavg()[0], 2)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
