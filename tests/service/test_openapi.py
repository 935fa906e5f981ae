"""The OpenAPI document is a contract a generated client can rely on: real requests to a live server
(one success and each error status of every main route) answer with a status and a media type that
the document lists for that route, and every JSON body validates against the documented schema."""

from __future__ import annotations

import re

import httpx
import numpy as np
import pytest

jsonschema = pytest.importorskip("jsonschema")

from embodiedsplat_client import Client  # noqa: E402
from embodiedsplat_server.app import ServiceThread  # noqa: E402
from svc_helpers import D, settings, small_frame  # noqa: E402

KEY = {"Authorization": "Bearer k-openapi"}
SID = "oa-map"
POSE = np.eye(4).tolist()
K = {"fx": 20.0, "fy": 20.0, "cx": 8.0, "cy": 8.0}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    st = settings(tmp_path_factory.mktemp("openapi"), api_keys=["k-openapi"], max_sessions=3,
                  max_body_bytes=64 * 1024, render_memory_mb=1, max_texts=4)
    with ServiceThread(st) as svc:
        with Client(svc.grpc_target, svc.http_url, api_key="k-openapi") as c:
            s = c.create_session(SID)
            assert s.stream([small_frame(0), small_frame(1, feature=1)]).acks[0].num_gaussians > 0
        with httpx.Client(base_url=svc.http_url, timeout=60) as h:
            doc = h.get("/openapi.json").json()
            yield svc, h, doc


def operation(doc: dict, method: str, path: str) -> dict:
    """The document's operation whose path template matches ``path``."""
    for template, item in doc["paths"].items():
        if re.fullmatch(re.sub(r"\{[^}]+\}", "[^/]+", template), path) and method.lower() in item:
            return item[method.lower()]
    raise AssertionError(f"{method} {path} is not in the document")


def check(doc: dict, r: httpx.Response, expect: int) -> None:
    """``r`` has status ``expect``, which the document lists for its route, with the media type it
    lists, and a JSON body that validates against the listed schema."""
    method, path = r.request.method, r.request.url.path
    assert r.status_code == expect, (method, path, r.status_code, r.text[:300])
    responses = operation(doc, method, path)["responses"]
    assert str(r.status_code) in responses, (method, path, r.status_code, sorted(responses))
    content = responses[str(r.status_code)].get("content", {})
    if r.status_code == 204:
        assert not r.content and not content
        return
    media = r.headers["content-type"].split(";")[0].strip()
    listed = {m.split(";")[0].strip(): body for m, body in content.items()}
    assert media in listed, (method, path, r.status_code, media, sorted(listed))
    schema = listed[media].get("schema", {})
    if media.endswith("json"):
        assert schema, (method, path, r.status_code, "empty schema")
        jsonschema.validate(r.json(), dict(schema, components=doc["components"]),
                            cls=jsonschema.Draft202012Validator)
    else:
        assert schema.get("type") == "string" and r.content, (method, path, schema)


def test_the_document_names_its_problems_auth_and_media_types(server):
    _, h, doc = server
    schemas = doc["components"]["schemas"]
    assert "HTTPValidationError" not in schemas and "ValidationError" not in schemas
    assert {"type", "title", "status", "detail", "code", "field", "errors", "limit", "limit_value"} <= set(
        schemas["Problem"]["properties"])
    assert doc["components"]["securitySchemes"]["bearerAuth"] == {**doc["components"]["securitySchemes"][
        "bearerAuth"], "type": "http", "scheme": "bearer"}
    for path, item in doc["paths"].items():
        for method, op in item.items():
            assert not [p for p in op.get("parameters", []) if p["name"].lower() == "authorization"], (method, path)
            if path.startswith("/v1/"):
                assert {"bearerAuth": []} in op["security"] and {} in op["security"], (method, path)
                assert "401" in op["responses"] and "404" in op["responses"] or path == "/v1/sessions"
            for status, resp in op["responses"].items():
                if status.startswith(("4", "5")):
                    assert list(resp["content"]) == ["application/problem+json"], (method, path, status)
                elif status != "204":
                    assert resp.get("content") and all(b.get("schema") for b in resp["content"].values()), (
                        method, path, status)
    assert list(doc["paths"]["/metrics"]["get"]["responses"]["200"]["content"])[0].startswith("text/plain")
    export = doc["paths"]["/v1/sessions/{sid}/export"]["get"]["responses"]["200"]["content"]
    assert {"application/octet-stream", "application/zip"} <= set(export)


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_pages_are_served_without_a_cdn(server, page):
    _, h, _ = server
    html = h.get(page)
    assert html.status_code == 200 and ("swagger" if page == "/docs" else "redoc") in html.text.lower()
    urls = re.findall(r"""(?:src|href|spec-url)=["']([^"']+)["']""", html.text) + re.findall(
        r"url: ?'([^']+)'", html.text)
    assert urls and not [u for u in urls if u.startswith(("http:", "https:", "//"))], urls
    assert "/openapi.json" in urls
    for u in urls:
        r = h.get(u)
        assert r.status_code == 200 and r.content, (u, r.status_code)
    if page == "/docs":   # Swagger UI 4 cannot show an OpenAPI 3.1 document; 5 can
        js = h.get(next(u for u in urls if u.endswith("swagger-ui-bundle.js"))).text
        assert h.get("/openapi.json").json()["openapi"].startswith("3.1") and '"5.' in js


def test_sessions_routes_answer_as_documented(server):
    _, h, doc = server
    check(doc, h.post("/v1/sessions", json={"session_id": "oa-a", "name": "a"}, headers=KEY), 201)
    check(doc, h.post("/v1/sessions", json={"session_id": "oa-a"}, headers=KEY), 409)
    check(doc, h.post("/v1/sessions", json={"session_id": "bad id!"}, headers=KEY), 422)
    check(doc, h.post("/v1/sessions", content=b'{"session_id": ', headers=KEY | {"content-type": "application/json"}),
          400)
    check(doc, h.post("/v1/sessions", json={"name": "x" * 70_000}, headers=KEY), 413)
    check(doc, h.post("/v1/sessions", json={}), 401)
    check(doc, h.post("/v1/sessions", json={"session_id": "oa-b"}, headers=KEY), 201)
    check(doc, h.post("/v1/sessions", json={"session_id": "oa-c"}, headers=KEY), 429)   # max_sessions = 3
    check(doc, h.get("/v1/sessions", headers=KEY), 200)
    check(doc, h.get("/v1/sessions"), 401)
    check(doc, h.get(f"/v1/sessions/{SID}", headers=KEY), 200)
    check(doc, h.get("/v1/sessions/nope", headers=KEY), 404)
    check(doc, h.get(f"/v1/sessions/{SID}", headers={"Authorization": "Bearer wrong"}), 401)
    check(doc, h.post(f"/v1/sessions/{SID}/snapshot", headers=KEY), 200)
    check(doc, h.post("/v1/sessions/nope/snapshot", headers=KEY), 404)
    check(doc, h.post(f"/v1/sessions/{SID}/snapshot"), 401)
    check(doc, h.delete("/v1/sessions/oa-b", headers=KEY), 204)
    check(doc, h.delete("/v1/sessions/oa-b", headers=KEY), 404)
    check(doc, h.delete("/v1/sessions/oa-a"), 401)
    check(doc, h.delete("/v1/sessions/oa-a", headers=KEY), 204)


def test_semantic_routes_answer_as_documented(server):
    _, h, doc = server
    q = f"/v1/sessions/{SID}/query"
    e0 = np.eye(D)[0].tolist()
    r = h.post(q, json={"embedding": e0, "top_k": 3}, headers=KEY)
    check(doc, r, 200)
    assert r.json()["queries"][0]["top"]
    check(doc, h.post(q, json={"text": "a chair"}, headers=KEY), 409)             # no text encoder
    check(doc, h.post(q, json={"embedding": [0.0] * D}, headers=KEY), 422)
    check(doc, h.post(q, json={"embedding": [1.0] * (D + 1)}, headers=KEY), 409)  # another feature dimension
    check(doc, h.post(q, json={"texts": ["a"] * 5}, headers=KEY), 422)            # over max_texts, limit named
    assert h.post(q, json={"texts": ["a"] * 5}, headers=KEY).json()["limit"] == "max_texts"
    check(doc, h.post(q, content=b"{nope", headers=KEY | {"content-type": "application/json"}), 400)
    check(doc, h.post(q, json={"embedding": [1.0] * 20_000}, headers=KEY), 413)
    check(doc, h.post("/v1/sessions/nope/query", json={"embedding": e0}, headers=KEY), 404)
    check(doc, h.post(q, json={"embedding": e0}), 401)

    s = f"/v1/sessions/{SID}/segment"
    check(doc, h.post(s, json={"embeddings": np.eye(D)[:2].tolist(), "labels": True}, headers=KEY), 200)
    check(doc, h.post(s, json={"embeddings": np.eye(D)[:2].tolist(), "labels": True},
                      headers=KEY | {"Accept": "application/vnd.msgpack"}), 200)
    check(doc, h.post(s, json={"classes": ["chair"]}, headers=KEY), 409)
    check(doc, h.post(s, json={"classes": []}, headers=KEY), 422)
    check(doc, h.post(s, content=b"[", headers=KEY | {"content-type": "application/json"}), 400)
    check(doc, h.post("/v1/sessions/nope/segment", json={"classes": ["a"]}, headers=KEY), 404)
    check(doc, h.post(s, json={"classes": ["a"]}), 401)


def test_render_and_export_answer_as_documented(server):
    _, h, doc = server
    rd = f"/v1/sessions/{SID}/render"
    view = {"pose": POSE, "intrinsics": K, "width": 16, "height": 16}
    r = h.post(rd, json=view, headers=KEY)
    check(doc, r, 200)
    assert r.content[:8] == b"\x89PNG\r\n\x1a\n"
    r = h.post(rd, json=view | {"mode": "depth"}, headers=KEY | {"Accept": "application/x-npy"})
    check(doc, r, 200)
    assert r.content[:6] == b"\x93NUMPY"
    check(doc, h.post(rd, json=view, headers=KEY | {"Accept": "application/vnd.msgpack"}), 200)
    check(doc, h.post(rd, json=view | {"mode": "heatmap", "text": "a chair"}, headers=KEY), 409)
    check(doc, h.post(rd, json=view | {"intrinsics": K | {"fx": -1.0}}, headers=KEY), 422)
    big = view | {"width": 512, "height": 512, "mode": "labels", "embeddings": np.eye(D).tolist()}
    r = h.post(rd, json=big, headers=KEY)   # over render_memory_mb = 1
    check(doc, r, 413)
    assert r.json()["limit"] == "render_memory_mb"
    check(doc, h.post(rd, content=b'{"pose"', headers=KEY | {"content-type": "application/json"}), 400)
    check(doc, h.post("/v1/sessions/nope/render", json=view, headers=KEY), 404)
    check(doc, h.post(rd, json=view), 401)

    ex = f"/v1/sessions/{SID}/export"
    for fmt, magic in (("ply", b"ply\n"), ("splat", b""), ("zip", b"PK")):
        r = h.get(ex, params={"format": fmt}, headers=KEY)
        check(doc, r, 200)
        assert r.content.startswith(magic) and r.content
    check(doc, h.get(ex, params={"format": "obj"}, headers=KEY), 422)
    check(doc, h.get(ex, params={"sh_degree": 9}, headers=KEY), 422)
    check(doc, h.get("/v1/sessions/nope/export", headers=KEY), 404)
    check(doc, h.get(ex), 401)


def test_viewer_and_operations_routes_answer_as_documented(server):
    _, h, doc = server
    check(doc, h.get(f"/v1/sessions/{SID}/splat", headers=KEY), 200)
    check(doc, h.get("/v1/sessions/nope/splat", headers=KEY), 404)
    check(doc, h.post(f"/v1/sessions/{SID}/scores", json={"embedding": np.eye(D)[0].tolist()}, headers=KEY), 200)
    check(doc, h.post(f"/v1/sessions/{SID}/scores", json={"text": "chair"}, headers=KEY), 409)
    check(doc, h.post(f"/v1/sessions/{SID}/scores", json={}, headers=KEY), 422)
    emb = {"embeddings": [np.eye(D)[0].tolist()], "indices": [0]}
    check(doc, h.post(f"/v1/sessions/{SID}/classes_of", json=emb, headers=KEY), 200)
    check(doc, h.post(f"/v1/sessions/{SID}/classes_of", json=emb | {"indices": []}, headers=KEY), 422)
    check(doc, h.get(f"/v1/sessions/{SID}/splat/updates", headers=KEY), 200)
    check(doc, h.get(f"/v1/sessions/{SID}/keyframes", headers=KEY), 200)
    check(doc, h.get("/healthz"), 200)
    check(doc, h.get("/readyz"), 200)
    r = h.get("/metrics", headers=KEY)
    check(doc, r, 200)
    assert b"# HELP" in r.content


def test_a_created_session_links_to_every_route_of_its_id(server):
    """OpenAPI links (what schemathesis' stateful phase and client generators follow): the session id a
    create / get answers is the ``sid`` of every session route."""
    _, _, doc = server
    session_ops = {op["operationId"] for path, item in doc["paths"].items() if "{sid}" in path
                   for method, op in item.items() if method in ("get", "post", "delete")}
    assert len(session_ops) >= 8
    for method, path, status in (("post", "/v1/sessions", "201"), ("get", "/v1/sessions/{sid}", "200")):
        links = operation(doc, method, path)["responses"][status]["links"]
        assert {link["operationId"] for link in links.values()} == session_ops
        assert all(link["parameters"] == {"path.sid": "$response.body#/session_id"} for link in links.values())
