"""The session options ``gravity`` and ``variant`` (REST and gRPC CreateSession): validated, given to the
session's map, kept across a restart, shown in the session's info."""

from __future__ import annotations

import json

import grpc
import httpx
import pytest
from embodiedsplat_client import Client, field_violations, pb
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.mappers import EngineMapperFactory
from embodiedsplat_server.sessions import SESSION_FILE, _read_session_file
from svc_helpers import settings


@pytest.fixture
def svc_dir(tmp_path):
    return tmp_path / "svc"


def test_gravity_reaches_the_map_and_survives_a_restart(svc_dir):
    g = [0.1, -9.7, 0.3]
    with ServiceThread(settings(svc_dir), mapper_factory=EngineMapperFactory()) as svc:
        r = httpx.post(f"{svc.http_url}/v1/sessions", json={"session_id": "imu", "gravity": g})
        assert r.status_code == 201, r.text
        assert r.json()["gravity"] == g
        assert svc.manager.get("imu").mapper.config.gravity == tuple(g)
        r = httpx.post(f"{svc.http_url}/v1/sessions", json={"session_id": "plain"})
        assert r.status_code == 201 and r.json()["gravity"] is None
        assert svc.manager.get("plain").mapper.config.gravity is None
        files = {sid: svc.manager.get(sid).directory / SESSION_FILE for sid in ("imu", "plain")}
    assert json.loads(files["imu"].read_text())["gravity"] == g
    with ServiceThread(settings(svc_dir), mapper_factory=EngineMapperFactory()) as svc:   # restored from disk
        assert svc.manager.get("imu").mapper.config.gravity == tuple(g)
        assert svc.manager.get("plain").mapper.config.gravity is None
        info = httpx.get(f"{svc.http_url}/v1/sessions/imu").json()
        assert info["gravity"] == g


@pytest.mark.parametrize("bad", [[0, 0, 0], [1, 2], [1, 2, 3, 4], ["down", 0, 0], 9.81, [None, 0, 1]])
def test_a_bad_gravity_is_a_422_naming_the_field(svc_dir, bad):
    with ServiceThread(settings(svc_dir), mapper_factory=EngineMapperFactory()) as svc:
        r = httpx.post(f"{svc.http_url}/v1/sessions", json={"session_id": "bad", "gravity": bad})
        assert r.status_code == 422, r.text
        assert "gravity" in r.text
        assert httpx.get(f"{svc.http_url}/v1/sessions/bad").status_code == 404   # nothing was created


def test_a_corrupt_gravity_in_the_session_file_is_ignored(tmp_path):
    path = tmp_path / SESSION_FILE
    for bad in ([0, 0, 0], [1, 2], "down", [float("nan"), 0, 1], [True, 0, 1e309]):
        path.write_text(json.dumps({"session_id": "s", "gravity": bad}))
        assert _read_session_file(path, "s")["gravity"] is None
    path.write_text(json.dumps({"session_id": "s", "gravity": [0, 0, -1]}))
    assert _read_session_file(path, "s")["gravity"] == [0.0, 0.0, -1.0]


# --- gRPC CreateSession --------------------------------------------------------------------------------


def test_grpc_gravity_and_variant_reach_the_map_and_survive_a_restart(svc_dir):
    g = [0.05, -9.8, 0.25]
    with ServiceThread(settings(svc_dir), mapper_factory=EngineMapperFactory()) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        c.create_session("imu", gravity=g)
        c.create_session("full3d", variant="full")
        c.create_session("plain")
        imu = c.stub.GetSession(pb.GetSessionRequest(session_id="imu"))
        assert list(imu.gravity) == g and imu.variant == "fast"
        full = c.stub.GetSession(pb.GetSessionRequest(session_id="full3d"))
        assert list(full.gravity) == [] and full.variant == "full"
        assert svc.manager.get("imu").mapper.config.gravity == tuple(g)
        assert svc.manager.get("full3d").mapper.config.variant == "full"
        assert svc.manager.get("plain").mapper.config.gravity is None
        assert svc.manager.get("plain").mapper.config.variant == "fast"
        assert httpx.get(f"{svc.http_url}/v1/sessions/full3d").json()["variant"] == "full"
    with ServiceThread(settings(svc_dir), mapper_factory=EngineMapperFactory()) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:   # restored from disk
        imu = c.stub.GetSession(pb.GetSessionRequest(session_id="imu"))
        assert list(imu.gravity) == g and svc.manager.get("imu").mapper.config.gravity == tuple(g)
        assert c.stub.GetSession(pb.GetSessionRequest(session_id="full3d")).variant == "full"


@pytest.mark.parametrize(("kw", "field", "seen"), [
    ({"gravity": [0.0, 0.0, 0.0]}, "gravity", "not all zero"),
    ({"gravity": [0.0, -1.0]}, "gravity", "got 2 values"),
    ({"gravity": [0.0, -1.0, 0.0, 1.0]}, "gravity", "got 4 values"),
    ({"gravity": [float("nan"), -1.0, 0.0]}, "gravity", "nan"),
    ({"gravity": [0.0, float("-inf"), 0.0]}, "gravity", "inf"),
    ({"variant": "slow"}, "variant", "'slow'"),
])
def test_a_bad_grpc_gravity_or_variant_is_invalid_argument_naming_the_field(svc_dir, kw, field, seen):
    with ServiceThread(settings(svc_dir), mapper_factory=EngineMapperFactory()) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        with pytest.raises(grpc.RpcError) as e:
            c.create_session("bad", **kw)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        (got_field, description), = field_violations(e.value)
        assert got_field == field and seen in description, description
        assert httpx.get(f"{svc.http_url}/v1/sessions/bad").status_code == 404   # nothing was created
        c.create_session("good", gravity=[0, 0, -1])   # the server goes on
