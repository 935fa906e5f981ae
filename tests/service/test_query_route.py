"""The /query route's serving path (session 10): a plain starlette route ahead of the documented FastAPI one,
answers written by orjson when it is installed, the service's event loop (uvloop when installed)."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
from embodiedsplat_client import iter_dataset
from embodiedsplat_server.app import event_loop_factory
from embodiedsplat_server.rest import json_response
from fastapi.responses import JSONResponse
from starlette.routing import Route
from svc_helpers import D, with_perception


def test_answers_parse_to_what_json_response_writes():
    """Small and large exponents, negative zero, unicode text, nested lists: the same values as JSONResponse."""
    rng = np.random.default_rng(0)
    content = {"session_id": "s-1", "num_gaussians": 1_387_340, "query_ms": 91.2345,
               "queries": [{"text": "mug \u00e9\u2028", "max_score": -0.0,
                            "top": [{"index": i, "xyz": [round(float(c), 5) for c in rng.standard_normal(3)],
                                     "score": float(s)} for i, s in enumerate(rng.standard_normal(10) * 1e-6)],
                            "boxes": [{"min": [1e-7, 2.5, 3.0], "max": [1e16, 2.6, 3.1], "count": 12}]}],
               "timings_ms": {"parse": 0.07, "answer_cached": 0, "gather": np.float64(1.25)}}   # a float subclass
    resp = json_response(content)
    assert resp.media_type == "application/json" and resp.status_code == 200
    assert json.loads(resp.body) == json.loads(JSONResponse(content).body) == content
    assert int(resp.headers["content-length"]) == len(resp.body)


def test_query_is_served_by_the_plain_route_with_the_same_answers_and_errors(server, client, redkitchen_dir):
    app_routes = [r for r in server.service.uvicorn.config.app.router.routes if getattr(r, "path", "") ==
                  "/v1/sessions/{sid}/query"]
    assert type(app_routes[0]) is Route and len(app_routes) == 2   # served first; the FastAPI route documents it
    s = client.create_session()
    s.stream(with_perception(iter_dataset(redkitchen_dir, limit=4)), total=4)
    h = client.http
    e = np.eye(D)[1]
    a = h.post(f"/v1/sessions/{s.id}/query", json={"embedding": e.tolist(), "top_k": 3, "boxes": 2})
    assert a.status_code == 200 and a.headers["content-type"] == "application/json", a.text
    body = a.json()
    assert body["session_id"] == s.id and len(body["queries"][0]["top"]) == 3
    assert body["queries"][0]["top"] == s.query(embedding=e.tolist(), top_k=3, boxes=2)["queries"][0]["top"]
    # errors go through the app's exception handlers: problem documents as on every other route
    missing = h.post("/v1/sessions/nope/query", json={"embedding": e.tolist()})
    assert missing.status_code == 404 and missing.headers["content-type"] == "application/problem+json"
    bad = h.post(f"/v1/sessions/{s.id}/query", json={"embedding": e.tolist(), "top_k": -1})
    assert bad.status_code == 422 and bad.json()["field"] == "top_k"
    malformed = h.post(f"/v1/sessions/{s.id}/query", content=b"{", headers={"content-type": "application/json"})
    assert malformed.status_code == 400 and malformed.json()["field"] == "body"
    wrong_method = h.get(f"/v1/sessions/{s.id}/query")
    assert wrong_method.status_code == 405 and wrong_method.headers["content-type"] == "application/problem+json"
    doc = h.get("/openapi.json").json()["paths"]["/v1/sessions/{sid}/query"]["post"]
    assert [p["name"] for p in doc["parameters"]] == ["sid"] and "requestBody" in doc and "200" in doc["responses"]


def test_event_loop_is_uvloop_when_installed():
    try:
        import uvloop
    except ImportError:
        assert event_loop_factory() is asyncio.new_event_loop
        pytest.skip("uvloop is not installed (the server extra installs it)")
    loop = event_loop_factory()()
    try:
        assert isinstance(loop, uvloop.Loop)
    finally:
        loop.close()
