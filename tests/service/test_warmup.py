"""Start-up warm-up: /readyz says ready only once every request path ran on a throwaway map, and the
first real requests after that compile no numba kernel (no timed assertions: compiled signatures
are counted)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.kernel_cache import compiled_signatures, kernel_dispatchers, use_kernel_cache
from embodiedsplat_server.mappers import EngineMapperFactory
from embodiedsplat.search import SAMPLE_ROWS
from embodiedsplat_server.warmup import SESSION_ID
from svc_helpers import settings

# Run in a fresh interpreter (the test process has compiled kernels for other tests already): start a
# service (warm-up on), count the compiled signatures at ready, send the requests a new user sends
# first (7-Scenes frames over gRPC, queries, a segmentation, renders), count again.
PROBE = r"""
import json, sys
import numpy as np
from embodiedsplat_client import Client, iter_dataset
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.kernel_cache import compiled_signatures
from embodiedsplat_server.settings import Settings
sys.path.insert(0, sys.argv[3])
from svc_helpers import D, settings, with_perception

out = {}
with ServiceThread(settings(sys.argv[1], warm_up=sys.argv[4] == "on")) as svc:
    out["ready"] = compiled_signatures()
    report = svc.service.warmup_report
    out["warmup_kernels"] = report.kernels if report is not None else {}
    with Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session()
        frames = list(with_perception(iter_dataset(sys.argv[2], limit=20)))
        res = s.stream(frames)
        assert not res.rejected, res.rejected
        rng = np.random.default_rng(0)
        e = np.eye(D, dtype=np.float32)
        s.query(embedding=e[0], top_k=5)
        for _ in range(4):
            s.query(embedding=e[:3], top_k=20)
        s.query(embedding=rng.standard_normal((12, D)).astype(np.float32), top_k=20)   # 9-16 columns: the 2nd
        s.query(embedding=rng.standard_normal((30, D)).astype(np.float32), top_k=20)   # register width; the widest
        s.query(embedding=rng.standard_normal(D).astype(np.float32), top_k=0, boxes=0)
        r = c.http.post(f"/v1/sessions/{s.id}/segment", json={"embeddings": e[:4].tolist(), "labels": True})
        assert r.status_code == 200, r.text
        pose = frames[10].pose
        pose = np.asarray(pose, dtype=np.float64).reshape(4, 4)
        K = (585.0, 585.0, 320.0, 240.0)
        s.render(pose, K, 320, 240, "rgb")
        s.render(pose, K, 320, 240, "depth", raw=True)
        s.render(pose, K, 640, 480, "heatmap", embedding=e[1])
        s.render(pose, K, 640, 480, "labels", embeddings=e[:4])
        out["after"] = compiled_signatures()
print(json.dumps(out))
"""


@pytest.mark.data
def test_first_requests_after_ready_compile_no_kernel(redkitchen_dir, tmp_path):
    env = dict(os.environ)
    # the kernel cache of this checkout (as a developer runs it), so the probe loads rather than compiles
    env.pop("NUMBA_CACHE_DIR", None)
    here = Path(__file__).parent
    run = subprocess.run([sys.executable, "-c", PROBE, str(tmp_path), str(redkitchen_dir), str(here), "on"],
                         capture_output=True, text=True, env=env, timeout=900)
    assert run.returncode == 0, run.stderr[-4000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    ready, after = out["ready"], out["after"]
    grown = {k: (ready.get(k, 0), n) for k, n in after.items() if n != ready.get(k, 0)}
    assert grown == {}, f"kernels compiled after ready (signatures at ready -> after): {grown}"
    # the warm-up itself is what compiled them: query scoring, selection, boxes, render, fusion, decode
    for name in ("embodiedsplat.kernels._nb_select_regs", "embodiedsplat.kernels._nb_argmax",
                 "embodiedsplat.kernels._nb_sum_q1", "embodiedsplat.kernels._nb_softmax_rows_int16",
                 "embodiedsplat.search.boxes._boxes",
                 "embodiedsplat.search.entry_index._candidates", "embodiedsplat.render.cpu._composite",
                 "embodiedsplat._fusion_numba._fuse_pairs_caches", "embodiedsplat_server.codec._metres_kernel"):
        assert out["warmup_kernels"].get(name, 0) >= 1, (name, out["warmup_kernels"])


class _Gate:
    """A mapper factory whose maps wait in their first ``add_frame`` until ``open`` is set."""

    def __init__(self):
        self.inner = EngineMapperFactory()
        self.open = threading.Event()
        self.perception = None

    def __call__(self):
        mapper = self.inner()
        add = mapper.add_frame

        def gated(frame):
            self.open.wait(600)
            return add(frame)

        mapper.add_frame = gated
        return mapper

    def from_state(self, state):
        return self.inner.from_state(state)


def test_readyz_waits_for_the_warm_up_and_it_leaves_no_trace(tmp_path):
    gate = _Gate()
    svc = ServiceThread(settings(tmp_path), mapper_factory=gate)
    started = threading.Thread(target=svc.__enter__, daemon=True)
    started.start()
    try:
        deadline = time.monotonic() + 300   # a bound for a broken start, not a timing assertion
        while svc.service.http_port == 0 or not hasattr(svc.service, "uvicorn") or not svc.service.uvicorn.started:
            assert time.monotonic() < deadline and started.is_alive(), "the HTTP server did not start"
            time.sleep(0.05)
        url = f"http://127.0.0.1:{svc.service.http_port}"
        assert httpx.get(url + "/healthz").status_code == 200          # alive while warming up
        r = httpx.get(url + "/readyz")
        assert r.status_code == 503 and r.headers["content-type"].startswith("application/problem+json")
        gate.open.set()
        started.join(600)
        assert not started.is_alive()
        assert httpx.get(url + "/readyz").json()["status"] == "ready"
        report = svc.service.warmup_report
        assert report is not None and report.num_gaussians > 2 * SAMPLE_ROWS   # the sampled query paths ran
        assert {"ingest", "stereo", "query", "segment", "render", "export"} <= set(report.seconds)
        # the warm-up map lived in its own manager: no session, no metrics, nothing in the data dir
        assert httpx.get(url + "/v1/sessions").json()["sessions"] == []
        assert SESSION_ID not in svc.manager.sessions
        reg = svc.service.metrics.registry
        for endpoint in ("query", "segment", "render"):
            assert reg.get_sample_value("embodiedsplat_query_latency_ms_count", {"endpoint": endpoint}) in (None, 0.0)
        assert reg.get_sample_value("embodiedsplat_frames_total", {"status": "APPLIED"}) in (None, 0.0)
        assert not any((tmp_path / "exports").glob("*")) and not any((tmp_path / "sessions").glob("*"))
    finally:
        gate.open.set()
        started.join(600)
        svc.stop()


def test_warm_up_off_is_ready_at_once(tmp_path):
    with ServiceThread(settings(tmp_path, warm_up=False)) as svc:
        assert svc.service.warmup_report is None
        assert httpx.get(svc.http_url + "/readyz").status_code == 200


def test_kernel_cache_points_every_cached_kernel_at_the_directory(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "operator"))
    try:
        # override=False keeps an operator's NUMBA_CACHE_DIR
        assert use_kernel_cache(tmp_path / "ignored", override=False) == (tmp_path / "operator").resolve()
        path = use_kernel_cache(tmp_path / "kernels")
        assert os.environ["NUMBA_CACHE_DIR"] == str(path) and path.is_dir()
        cached = [d for d in kernel_dispatchers() if d._cache.__class__.__name__ != "NullCache"]
        names = {f"{d.__module__}.{d.__name__}" for d in cached}   # engine and server kernels alike
        assert {"embodiedsplat.kernels._nb_select", "embodiedsplat.render.cpu._composite",
                "embodiedsplat._fusion_numba._fuse_pairs", "embodiedsplat.search.boxes._boxes"} <= names
        for d in cached:           # defined before the call, re-pointed: their files go there now
            assert Path(d._cache._cache_path).is_relative_to(path), (d.__name__, d._cache._cache_path)
    finally:
        monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
        use_kernel_cache(None)     # numba's default places again, for the rest of the session
    assert all(not Path(d._cache._cache_path).is_relative_to(tmp_path) for d in kernel_dispatchers()
               if d._cache.__class__.__name__ != "NullCache")


def test_signatures_are_counted_per_kernel():
    sig = compiled_signatures()
    assert all(isinstance(v, int) and v >= 0 for v in sig.values())
    assert "embodiedsplat.kernels._nb_select" in sig
