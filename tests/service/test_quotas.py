"""Per-API-key quotas (issue 12): sessions per key, and requests per second per key (token bucket):
429 + Retry-After on REST, RESOURCE_EXHAUSTED on gRPC, one key's use never limits another."""

from __future__ import annotations

import grpc
import httpx
import pytest
from google.rpc import error_details_pb2
from grpc_status import rpc_status
from embodiedsplat_client import Client, pb
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.quotas import KeyRateLimiter, RateLimited
from svc_helpers import settings


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_token_bucket_allows_the_burst_then_refills_at_the_rate():
    clock = FakeClock()
    lim = KeyRateLimiter(rate=4.0, burst=3, clock=clock)
    for _ in range(3):
        lim.admit("a")
    with pytest.raises(RateLimited) as e:
        lim.admit("a")
    assert e.value.retry_after_s == pytest.approx(0.25) and e.value.retry_after == "1"
    assert e.value.http == 429 and e.value.code == "RESOURCE_EXHAUSTED" and e.value.limit == "key_requests_per_s"
    lim.admit("b")                        # another key has its own bucket
    clock.t += 0.5                        # 2 tokens back, never more than the burst
    lim.admit("a")
    lim.admit("a")
    with pytest.raises(RateLimited):
        lim.admit("a")
    clock.t += 100.0
    for _ in range(3):
        lim.admit("a")
    with pytest.raises(RateLimited) as e:
        lim.admit("a")
    assert e.value.retry_after_s == pytest.approx(0.25)


def test_no_key_or_rate_zero_is_never_limited():
    lim = KeyRateLimiter(rate=1.0, burst=1, clock=FakeClock())
    for _ in range(50):
        lim.admit(None)                   # auth off: no tenant to meter
    off = KeyRateLimiter(rate=0.0, burst=1, clock=FakeClock())
    for _ in range(50):
        off.admit("a")


def auth(key: str) -> dict:
    return {"Authorization": f"Bearer {key}"}


def test_sessions_per_key_quota(tmp_path):
    st = settings(tmp_path, api_keys=["k1", "k2"], mapper="noop", max_sessions_per_key=2, max_sessions=8)
    with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url, api_key="k1") as c1:
        url = svc.http_url
        c1.create_session()                                             # gRPC
        assert httpx.post(f"{url}/v1/sessions", json={}, headers=auth("k1")).status_code == 201   # REST
        r = httpx.post(f"{url}/v1/sessions", json={"session_id": "third"}, headers=auth("k1"))
        assert r.status_code == 429 and r.headers["content-type"] == "application/problem+json"
        p = r.json()
        assert (p["code"], p["limit"], p["limit_value"]) == ("RESOURCE_EXHAUSTED", "max_sessions_per_key", 2), p
        with pytest.raises(grpc.RpcError) as e:
            c1.create_session("third")
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "max_sessions_per_key" in e.value.details()
        listed = httpx.get(f"{url}/v1/sessions", headers=auth("k1")).json()
        ids = [s["session_id"] for s in (listed["sessions"] if isinstance(listed, dict) else listed)]
        assert len(ids) == 2 and "third" not in ids                       # nothing was created
        # the other key is not limited by k1's sessions; a freed slot can be used again
        assert httpx.post(f"{url}/v1/sessions", json={"session_id": "third"}, headers=auth("k2")).status_code == 201
        assert httpx.delete(f"{url}/v1/sessions/{ids[0]}", headers=auth("k1")).status_code == 204
        assert httpx.post(f"{url}/v1/sessions", json={"session_id": "third"}, headers=auth("k1")).status_code == 201


def test_requests_per_key_rate_limit_rest_and_grpc(tmp_path):
    # 0.001/s: no token comes back within the test, so the outcome does not depend on timing
    st = settings(tmp_path, api_keys=["k1", "k2"], mapper="noop", key_requests_per_s=0.001, key_burst=3)
    with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url, api_key="k1") as c1:
        url = svc.http_url
        for _ in range(3):
            assert httpx.get(f"{url}/v1/sessions", headers=auth("k1")).status_code == 200
        r = httpx.get(f"{url}/v1/sessions", headers=auth("k1"))
        assert r.status_code == 429 and r.headers["content-type"] == "application/problem+json"
        assert int(r.headers["Retry-After"]) >= 1
        p = r.json()
        assert (p["code"], p["limit"], p["limit_value"]) == ("RESOURCE_EXHAUSTED", "key_requests_per_s", 0.001), p
        # the same bucket meters gRPC calls
        with pytest.raises(grpc.RpcError) as e:
            c1.stub.GetSession(pb.GetSessionRequest(session_id="x"), metadata=(("authorization", "Bearer k1"),))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert int(dict(e.value.trailing_metadata())["retry-after"]) >= 1
        quota = error_details_pb2.QuotaFailure()   # the google.rpc detail names the setting
        assert rpc_status.from_call(e.value).details[0].Unpack(quota)
        assert quota.violations[0].subject == "key_requests_per_s"
        # k2 has its own bucket; a wrong key is still 401, not 429; open endpoints stay open
        assert httpx.get(f"{url}/v1/sessions", headers=auth("k2")).status_code == 200
        assert httpx.get(f"{url}/v1/sessions", headers=auth("nope")).status_code == 401
        assert httpx.get(f"{url}/healthz").status_code == 200


def _ids(url: str, key: str) -> list[str]:
    listed = httpx.get(f"{url}/v1/sessions", headers=auth(key)).json()
    return sorted(s["session_id"] for s in (listed["sessions"] if isinstance(listed, dict) else listed))


def test_sessions_restored_at_start_count_against_the_per_key_quota(tmp_path):
    st = settings(tmp_path, api_keys=["k1", "k2"], mapper="noop", max_sessions_per_key=2, max_sessions=8)
    with ServiceThread(st) as svc:
        for sid in ("a", "b"):
            assert httpx.post(f"{svc.http_url}/v1/sessions", json={"session_id": sid},
                              headers=auth("k1")).status_code == 201
    with ServiceThread(st) as svc:                        # a restart: both come back from disk
        url = svc.http_url
        assert _ids(url, "k1") == ["a", "b"]
        r = httpx.post(f"{url}/v1/sessions", json={"session_id": "c"}, headers=auth("k1"))
        assert r.status_code == 429 and r.json()["limit"] == "max_sessions_per_key", r.text
        with Client(svc.grpc_target, url, api_key="k1") as c1, pytest.raises(grpc.RpcError) as e:
            c1.create_session("c")
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert httpx.post(f"{url}/v1/sessions", json={}, headers=auth("k2")).status_code == 201   # k2 unaffected
        # a session unloaded while idle still counts: it comes back on its next request
        assert svc.manager.evict(svc.manager.get("a", "k1"))
        assert len(svc.manager.evicted) == 1
        assert httpx.post(f"{url}/v1/sessions", json={"session_id": "c"}, headers=auth("k1")).status_code == 429
        assert httpx.delete(f"{url}/v1/sessions/b", headers=auth("k1")).status_code == 204
        assert httpx.post(f"{url}/v1/sessions", json={"session_id": "c"}, headers=auth("k1")).status_code == 201
        assert _ids(url, "k1") == ["a", "c"]              # listing reloads the unloaded one


def test_a_lowered_quota_keeps_every_restored_session_but_refuses_new_ones(tmp_path):
    st = settings(tmp_path, api_keys=["k1"], mapper="noop", max_sessions_per_key=3, max_sessions=8)
    with ServiceThread(st) as svc:
        for sid in ("a", "b", "c"):
            assert httpx.post(f"{svc.http_url}/v1/sessions", json={"session_id": sid},
                              headers=auth("k1")).status_code == 201
    with ServiceThread(st.model_copy(update={"max_sessions_per_key": 1})) as svc:
        url = svc.http_url
        assert _ids(url, "k1") == ["a", "b", "c"]         # no data is dropped over a setting
        assert httpx.post(f"{url}/v1/sessions", json={}, headers=auth("k1")).status_code == 429
        for sid in ("a", "b"):
            assert httpx.delete(f"{url}/v1/sessions/{sid}", headers=auth("k1")).status_code == 204
        assert httpx.post(f"{url}/v1/sessions", json={}, headers=auth("k1")).status_code == 429   # 1 of 1 left
        assert httpx.delete(f"{url}/v1/sessions/c", headers=auth("k1")).status_code == 204
        assert httpx.post(f"{url}/v1/sessions", json={}, headers=auth("k1")).status_code == 201
