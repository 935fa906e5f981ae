"""Prometheus metrics of one service instance (its own registry; scraped at /metrics)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily

_MS_BUCKETS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000)


class Metrics:
    def __init__(self):
        self.registry = CollectorRegistry()
        self.stage = Histogram(
            "embodiedsplat_frame_stage_ms", "Per-stage frame processing time (ms)", ["stage"],
            buckets=_MS_BUCKETS, registry=self.registry,
        )
        self.queue_wait = Histogram(
            "embodiedsplat_frame_queue_wait_ms", "Time a frame waited in its session queue (ms)",
            buckets=_MS_BUCKETS, registry=self.registry,
        )
        self.query = Histogram(
            "embodiedsplat_query_latency_ms", "REST query latency (ms)", ["endpoint"],
            buckets=_MS_BUCKETS, registry=self.registry,
        )
        self.frames = Counter(
            "embodiedsplat_frames", "Frames processed by outcome", ["status"], registry=self.registry
        )
        self.manager = None
        self.registry.register(self)

    def observe_frame(self, timings_ms: dict, wait_ms: float) -> None:
        for stage, ms in timings_ms.items():
            self.stage.labels(stage).observe(float(ms))
        self.queue_wait.observe(wait_ms)

    def collect(self):  # custom collector: aggregates read from the session manager at scrape time
        sessions = GaugeMetricFamily("embodiedsplat_sessions", "Open sessions")
        sessions.add_metric([], len(self.manager.sessions) if self.manager is not None else 0)
        yield sessions

    def describe(self):
        return []

    def render(self, sessions=None) -> bytes:
        """The exposition text; per-session gauges (labelled with session ids) only for ``sessions``
        (the caller decides who may see which: with API keys, the sessions of the key presented)."""
        text = generate_latest(self.registry)
        if sessions:
            per = CollectorRegistry()
            per.register(_PerSession(list(sessions)))
            text += generate_latest(per)
        return text


class _PerSession:
    def __init__(self, sessions):
        self.sessions = sessions

    def collect(self):
        gaussians = GaugeMetricFamily("embodiedsplat_gaussians", "Gaussians per session", labels=["session"])
        depth = GaugeMetricFamily("embodiedsplat_queue_depth", "Queued frames per session", labels=["session"])
        for s in self.sessions:
            gaussians.add_metric([s.id], s.num_gaussians)
            depth.add_metric([s.id], s.queue_depth)
        yield from (gaussians, depth)

    def describe(self):
        return []
