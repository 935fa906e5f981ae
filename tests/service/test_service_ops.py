"""Operations: snapshot + restart, API keys on REST and gRPC, health / reflection / metrics, SIGTERM drain."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import grpc
import httpx
import numpy as np
import pytest
from embodiedsplat_client import Client, iter_dataset, pb
from embodiedsplat_server.app import ServiceThread
from svc_helpers import D, settings, with_perception


def test_snapshot_restart_restores_identical_session(tmp_path, redkitchen_dir):
    frames = list(with_perception(iter_dataset(redkitchen_dir, limit=15)))
    with ServiceThread(settings(tmp_path)) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session("kitchen-1", name="k")
        s.stream(frames)
        snap = s.snapshot()
        assert snap["bytes"] > 0 and snap["frames_processed"] == 15
        before = s.stats()
        q_before = s.query(embedding=np.eye(D)[0].tolist(), top_k=5)
    with ServiceThread(settings(tmp_path)) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.session("kitchen-1")
        after = s.stats()
        for key in ("frames_received", "frames_processed", "keyframes", "num_gaussians", "codebook_size",
                    "last_seq", "embedding_space", "name", "semantic_memory_bytes"):
            assert after[key] == before[key], key
        assert after["map"] == before["map"]
        assert s.query(embedding=np.eye(D)[0].tolist(), top_k=5)["queries"] == q_before["queries"]
        assert s.info().last_seq == 14
        with pytest.raises(grpc.RpcError) as e:   # resumes after last_seq only
            s.stream(frames[:1])
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION


def test_api_key_enforced_on_rest_and_grpc(tmp_path):
    st = settings(tmp_path, api_keys=["key-a", "key-b"], mapper="noop")
    with ServiceThread(st) as svc:
        base = svc.http_url
        assert httpx.get(f"{base}/v1/sessions").status_code == 401
        r = httpx.get(f"{base}/v1/sessions", headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json"
        assert httpx.get(f"{base}/healthz").status_code == 200
        for key in (None, "wrong"):
            with Client(svc.grpc_target, base, api_key=key) as c, pytest.raises(grpc.RpcError) as e:
                c.create_session()
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with Client(svc.grpc_target, base, api_key="key-a") as a, Client(svc.grpc_target, base, api_key="key-b") as b:
            s = a.create_session()
            assert [x["session_id"] for x in a.sessions()] == [s.id]
            assert b.sessions() == []
            with pytest.raises(grpc.RpcError) as e:   # another key does not see the session
                b.session(s.id).info()
            assert e.value.code() == grpc.StatusCode.NOT_FOUND
            assert b.http.get(f"/v1/sessions/{s.id}").status_code == 404


def test_health_reflection_metrics(server, client):
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    ch = grpc.insecure_channel(server.grpc_target)
    resp = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service="embodiedsplat.v1.Ingest"))
    assert resp.status == health_pb2.HealthCheckResponse.SERVING
    stub = reflection_pb2_grpc.ServerReflectionStub(ch)
    (answer,) = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]))
    names = {s.name for s in answer.list_services_response.service}
    assert "embodiedsplat.v1.Ingest" in names and "grpc.health.v1.Health" in names
    assert client.http.get("/healthz").json() == {"status": "ok"}
    assert client.http.get("/readyz").status_code == 200
    client.create_session()
    text = client.http.get("/metrics").text
    for name in ("embodiedsplat_sessions", "embodiedsplat_frame_queue_wait_ms", "embodiedsplat_query_latency_ms",
                 "embodiedsplat_frame_stage_ms", "embodiedsplat_gaussians", "embodiedsplat_queue_depth"):
        assert name in text, name


def test_sigterm_drains_and_snapshots(tmp_path, redkitchen_dir):
    env = dict(os.environ, EMBODIEDSPLAT_PERCEPTION="supplied", EMBODIEDSPLAT_LOG_LEVEL="warning")
    cmd = [sys.executable, "-m", "embodiedsplat_server", "--grpc-host", "127.0.0.1", "--grpc-port", "0",
           "--http-host", "127.0.0.1", "--http-port", "0", "--data-dir", str(tmp_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)
    try:
        line = ""
        deadline = time.time() + 120
        while "grpc port" not in line and time.time() < deadline:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "server exited early"
        grpc_port, http_port = (int(x) for x in line.replace(",", "").split()[3::3])
        with Client(f"127.0.0.1:{grpc_port}", f"http://127.0.0.1:{http_port}") as c:
            s = c.create_session("drained")
            result = s.stream(with_perception(iter_dataset(redkitchen_dir, limit=6)))
            assert len(result.acks) == 6
            expected = s.stats()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(120) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    # the SIGTERM snapshot holds all 6 frames (seqs 0..5)
    assert (tmp_path / "sessions" / "drained" / f"snap-{6:020d}.snap").exists()
    with ServiceThread(settings(tmp_path)) as svc, Client(svc.grpc_target, svc.http_url) as c:
        got = c.session("drained").stats()
        assert got["num_gaussians"] == expected["num_gaussians"] and got["frames_processed"] == 6
        assert got["map"] == expected["map"]


def test_too_many_sessions_and_draining(tmp_path):
    with ServiceThread(settings(tmp_path, max_sessions=1, mapper="noop")) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        c.create_session()
        with pytest.raises(grpc.RpcError) as e:
            c.create_session()
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert c.http.post("/v1/sessions", json={}).status_code == 429
        svc.manager.draining = True
        with pytest.raises(grpc.RpcError) as e:
            c.session(c.sessions()[0]["session_id"]).add_frame(pb.Frame(seq=1))
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        assert c.http.get("/readyz").status_code == 503
        svc.manager.draining = False
