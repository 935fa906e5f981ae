"""The process: one asyncio loop running the grpc.aio server and uvicorn side by side.

``embodiedsplat-server --grpc-port 50051 --http-port 8080 --data-dir ./data --device cpu``
"""

from __future__ import annotations

import asyncio
import functools
import gc
import logging
import os
import signal
import socket
import sys
import threading
import time

import uvicorn

from .codec import decode_record, record_pose
from .grpc_service import SERVICE_NAME, build_server
from .kernel_cache import use_kernel_cache
from .mappers import EngineMapperFactory, NoopMapperFactory, load_perception
from .metrics import Metrics
from .rest import create_app
from .sessions import SessionManager
from .settings import Settings, parse_args
from .viewer_api import add_viewer

log = logging.getLogger("embodiedsplat.server")


def _uvloop():
    try:
        import uvloop
    except ImportError:
        return None
    return uvloop


def event_loop_factory():
    """The service's event loop: uvloop's when it is installed (the ``server`` extra; as uvicorn's
    ``loop="auto"`` picks), else asyncio's. uvloop's loop costs the HTTP path less CPU per request."""
    uv = _uvloop()
    return asyncio.new_event_loop if uv is None else uv.new_event_loop


class Service:
    """Start with ``await service.start()`` inside a running loop; ``await service.stop()`` drains."""

    def __init__(self, settings: Settings, perception=None, mapper_factory=None):
        self.settings = settings
        self.perception = perception
        self.mapper_factory = mapper_factory
        self.grpc_port = self.http_port = 0
        self._ready = False
        self.warmup_report = None   # a WarmupReport once the warm-up ran

    async def start(self) -> None:
        s = self.settings
        if self.mapper_factory is None:
            if s.mapper in ("noop", "noop-decode-all"):
                self.mapper_factory = NoopMapperFactory(decode_all=s.mapper == "noop-decode-all")
            else:
                if self.perception is None:
                    self.perception = await asyncio.to_thread(load_perception, s.perception, s.device,
                                                             s.cache_path, s.perception_model_path)
                self.mapper_factory = EngineMapperFactory(s.device, self.perception, config={
                    "codebook_dtype": s.codebook_dtype, "semantic_weight_dtype": s.semantic_weight_dtype})
        self.metrics = Metrics()
        # the frame log stores frames as received (a skipped one as its header); recovery runs the keyframe
        # test on a record's header pose and decodes the frames it keeps with the gRPC layer's decoder
        self.manager = SessionManager(s, self.mapper_factory, self.perception, self.metrics,
                                      decode_record=functools.partial(decode_record, max_pixels=s.max_image_pixels,
                                                                    world_bound=s.world_bound_m),
                                      record_pose=functools.partial(record_pose, world_bound=s.world_bound_m))
        self.metrics.manager = self.manager
        if s.text_vocabulary and self.manager.text_cache is None:
            from embodiedsplat.errors import ConfigError

            self.manager.shutdown()
            raise ConfigError("text_vocabulary", "--text-vocabulary needs a text encoder (a perception backend other "
                              "than 'supplied')")
        s.snapshot_dir.mkdir(parents=True, exist_ok=True)
        if s.restore:
            restored = await asyncio.to_thread(self.manager.restore_all)
            if restored:
                log.info("restored %d session(s): %s", len(restored), ", ".join(restored))
        self.manager.start_snapshotter()
        self.grpc, self.grpc_port, self.health = build_server(self.manager, s.grpc_host, s.grpc_port)
        await self.grpc.start()
        # IPPROTO_TCP explicitly: asyncio sets TCP_NODELAY on accepted connections only for sockets whose
        # proto is TCP; without it every keep-alive answer waits for the client's delayed ACK (~40 ms).
        family = socket.AF_INET6 if ":" in s.http_host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((s.http_host, s.http_port))
        self.http_port = sock.getsockname()[1]
        app = create_app(self.manager, self.metrics, ready=lambda: self._ready)
        add_viewer(app, self.manager)  # GET /viewer (the page), .../splat and .../scores
        config = uvicorn.Config(app, log_level=s.log_level.lower(), lifespan="off", access_log=False)
        self.uvicorn = uvicorn.Server(config)
        self.uvicorn.install_signal_handlers = lambda: None  # we own SIGTERM
        self._http_task = asyncio.create_task(self.uvicorn.serve(sockets=[sock]))
        while not self.uvicorn.started:
            if self._http_task.done():
                self._http_task.result()
            await asyncio.sleep(0.01)
        if s.warm_up:  # /healthz answers meanwhile; /readyz and gRPC health say ready only once warm
            await self._warm_up()
        if s.text_vocabulary:
            await self._encode_vocabulary()
        from grpc_health.v1 import health_pb2

        for name in ("", SERVICE_NAME):
            await self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        self._ready = True
        log.info("serving gRPC on %s:%d and HTTP on %s:%d (device %s, perception %s, mapper %s)",
                 s.grpc_host, self.grpc_port, s.http_host, self.http_port, s.device, s.perception, s.mapper)
        from .exposure import unauthenticated_exposure

        if (warning := unauthenticated_exposure(s)) is not None:
            log.warning("%s", warning)

    async def _warm_up(self) -> None:
        from .warmup import warm_up

        s = self.settings
        log.info("warming up (kernel cache %s)", os.environ.get("NUMBA_CACHE_DIR") or "numba's default")
        report = await asyncio.to_thread(warm_up, s, self.mapper_factory, self.perception)
        log.info("warm-up done in %.2f s (%s; %d kernel signature(s) compiled or loaded)", report.total_s,
                 ", ".join(f"{k} {v:.2f} s" for k, v in report.seconds.items()), sum(report.kernels.values()))
        self.warmup_report = report

    async def _encode_vocabulary(self) -> None:
        """--text-vocabulary: encode the prompts now (before ready), pinned in the text cache."""
        t = time.perf_counter()
        n = await asyncio.to_thread(self.manager.text_cache.pin, self.settings.text_vocabulary)
        log.info("text vocabulary: %d prompt(s) encoded in %.2f s", n, time.perf_counter() - t)

    async def stop(self, snapshot: bool | None = None) -> None:
        """Graceful stop: refuse new frames, drain the queues, snapshot, then close both servers."""
        from grpc_health.v1 import health_pb2

        snapshot = self.settings.snapshot_on_shutdown if snapshot is None else snapshot
        self._ready = False
        for name in ("", SERVICE_NAME):
            await self.health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        drained = await asyncio.to_thread(self.manager.drain, self.settings.drain_timeout_s)
        if not drained:
            log.warning("queues did not drain within %.0f s", self.settings.drain_timeout_s)
        await self.grpc.stop(grace=1.0)
        if snapshot:
            paths = await asyncio.to_thread(self.manager.snapshot_all)
            log.info("wrote %d snapshot(s)", len(paths))
        self.uvicorn.should_exit = True
        await self._http_task
        self.manager.shutdown()


async def serve(settings: Settings) -> None:
    service = Service(settings)
    await service.start()
    # what start-up loaded (modules, models, the warm-up's kernels) lives as long as the process: out of the
    # collector's sight, a full collection no longer walks it (a pause that every in-flight request waited for)
    gc.collect()
    gc.freeze()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    print(f"embodiedsplat-server: grpc port {service.grpc_port}, http port {service.http_port}", flush=True)
    await stop.wait()
    log.info("shutting down: draining")
    await service.stop()
    log.info("stopped")


class ServiceThread:
    """A service on its own loop in a background thread (tests, benchmarks, notebooks)."""

    def __init__(self, settings: Settings, perception=None, mapper_factory=None):
        self.service = Service(settings, perception, mapper_factory)
        self.loop = event_loop_factory()()
        self._thread = threading.Thread(target=self.loop.run_forever, name="service-loop", daemon=True)

    def __enter__(self) -> ServiceThread:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self.service.start(), self.loop).result(900)  # a cold warm-up compiles
        return self

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.service.grpc_port}"

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.service.http_port}"

    @property
    def manager(self) -> SessionManager:
        return self.service.manager

    def stop(self, snapshot: bool | None = None) -> None:
        if self.loop.is_running():
            asyncio.run_coroutine_threadsafe(self.service.stop(snapshot), self.loop).result(300)
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(30)

    def __exit__(self, *exc) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    settings = parse_args(argv)
    # the process's kernel cache, before anything compiles (an explicit --cache-dir wins over NUMBA_CACHE_DIR)
    use_kernel_cache(settings.cache_path / "numba", override="cache_dir" in settings.model_fields_set)
    if settings.gil_switch_ms:
        sys.setswitchinterval(settings.gil_switch_ms / 1e3)   # the process owns it, as the torch threads
    if settings.torch_threads:
        import torch

        torch.set_num_threads(settings.torch_threads)  # the process owns this setting, not the engine
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from embodiedsplat.errors import ConfigError

    try:
        uv = _uvloop()   # the loop of event_loop_factory(); uvloop.run: asyncio.run on its loop (Python 3.10 too)
        (asyncio.run if uv is None else uv.run)(serve(settings))
    except ConfigError as exc:  # a setting the service cannot start with (e.g. --perception-model-path)
        print(f"embodiedsplat-server: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
