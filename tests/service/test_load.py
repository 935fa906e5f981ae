"""The load test of issue 12 as a bounded CI suite (bench/load.py's generator, small frames, ~30-60 s on
2 cores): concurrent REST query clients while one client streams frames into the same session, then
create / stream / query / delete cycles. Asserted: no request fails and none is a server error, every
deleted session (and its map) is freed, the process's RSS stays within a generous bound over the
cycles. Nothing is timed: the figures go to bench/load.py --json."""

from __future__ import annotations

import asyncio
import gc
import sys
import threading
import time
import weakref
from pathlib import Path

import httpx
import numpy as np
import pytest
from embodiedsplat_client import Client
from embodiedsplat_server.app import ServiceThread
from svc_helpers import D, settings, small_frame

_BENCH = str(Path(__file__).resolve().parents[2] / "bench")
sys.path.insert(0, _BENCH)
import load  # noqa: E402  (bench/load.py: Tally, looped, stream_into, query_clients, rss_mb)

sys.path.remove(_BENCH)   # bench's module names (service, render, ...) stay out of the other tests' way

LOAD_S = 20.0          # the concurrent phase
CLIENTS = 8            # query clients beside the one streaming client
CYCLES = 8             # create / stream / query / delete
CYCLE_FRAMES = 8
RSS_BOUND_MB = 150.0   # growth over the cycles after the first (warm) one; a leaked 32x32 map is ~1 MB a
                       # cycle, the batcher leak of issue 12 row 11 was ~140 MB a cycle on 640x480 frames


def frames(n: int = 24) -> list:
    """32x32 frames of a wall seen from a camera sliding sideways (new surface every frame), supplied
    perception with rotating basis features."""
    out = []
    for i in range(n):
        pose = np.eye(4)
        pose[0, 3] = 0.08 * i
        out.append(small_frame(i, pose=pose, K=(40.0, 40.0, 16.0, 16.0), feature=i % D, size=32))
    return out


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    st = settings(tmp_path_factory.mktemp("load"), queue_size=16)
    with ServiceThread(st) as svc:
        yield svc


def test_concurrent_queries_while_streaming_have_no_errors(server):
    tally = load.Tally()
    base = frames()
    with Client(server.grpc_target, server.http_url) as c:
        s = c.create_session("load")
        assert load.stream_into(s, base[:3], tally) == 3
        deadline = time.monotonic() + LOAD_S
        streamed = [0]
        streamer = threading.Thread(target=lambda: streamed.__setitem__(
            0, load.stream_into(s, load.looped(base, 3, deadline), tally)))
        streamer.start()
        lat = asyncio.run(load.query_clients(server.http_url, f"/v1/sessions/{s.id}/query", CLIENTS, deadline,
                                             tally, seed=1, dim=D))
        streamer.join(120)
        assert not streamer.is_alive()
        info = s.stats()
        assert c.http.delete(f"/v1/sessions/{s.id}").status_code == 204
    print(f"load: {len(lat)} queries, {streamed[0]} frames streamed, {info['num_gaussians']} Gaussians, "
          f"errors {tally.errors}")
    assert (tally.errors, tally.server_errors) == (0, 0), tally.samples
    assert len(lat) >= CLIENTS and streamed[0] >= 5          # both sides really ran concurrently
    assert info["frames_processed"] == 3 + streamed[0] and info["frames_rejected"] == 0
    assert info["num_gaussians"] > 0


def test_cycles_free_every_session_and_keep_rss_bounded(server):
    tally = load.Tally()
    base = frames()
    q = np.eye(D)[0].tolist()
    rss, refs = [], []
    with Client(server.grpc_target, server.http_url) as c, httpx.Client(base_url=server.http_url, timeout=60) as h:
        for i in range(CYCLES):
            s = c.create_session(f"cycle-{i}")
            assert load.stream_into(s, load.looped(base, 0, count=CYCLE_FRAMES), tally) == CYCLE_FRAMES
            live = server.manager.get(s.id)
            refs.append((weakref.ref(live), weakref.ref(live.mapper)))
            del live
            for k in range(6):
                r = h.post(f"/v1/sessions/{s.id}/query", json={"embedding": np.roll(q, k).tolist(), "top_k": 10})
                if r.status_code != 200:
                    tally.error(f"cycle query: HTTP {r.status_code} {r.text}", server=r.status_code >= 500)
            r = h.get(f"/v1/sessions/{s.id}/export", params={"format": "ply"})
            if r.status_code != 200 or not r.content.startswith(b"ply"):
                tally.error(f"export: HTTP {r.status_code}", server=r.status_code >= 500)
            assert h.delete(f"/v1/sessions/{s.id}").status_code == 204
            assert h.get(f"/v1/sessions/{s.id}").status_code == 404
            assert not (server.manager.settings.snapshot_dir / s.id).exists()   # its files went too
            gc.collect()
            alive = [k for k, (a, b) in enumerate(refs) if a() is not None or b() is not None]
            assert alive == [], f"sessions of cycles {alive} outlived their DELETE"
            rss.append(load.rss_mb("self"))
        listed = h.get("/v1/sessions").json()
    assert (listed["sessions"] if isinstance(listed, dict) else listed) == []
    print(f"cycles: RSS MiB {[round(x, 1) for x in rss]}, errors {tally.errors}")
    assert (tally.errors, tally.server_errors) == (0, 0), tally.samples
    assert rss[-1] - rss[0] < RSS_BOUND_MB, rss
