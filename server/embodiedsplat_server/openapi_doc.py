"""The REST API's OpenAPI document: answer models, the problem document, media types, bearer auth,
and the Swagger UI / ReDoc pages served from a package's files (``fastapi-offline``: no CDN).

The routes declare what they answer (``responses=answers(Model, 404, 409, ...)``); :func:`install`
finishes the document FastAPI generates: the :class:`Problem` schema replaces FastAPI's
``HTTPValidationError`` (never sent: every error is ``application/problem+json``), the
``authorization`` header parameter becomes an HTTP bearer security scheme, and ``/metrics`` is
Prometheus text.
"""

# No ``from __future__ import annotations``: pydantic / FastAPI read these annotations at runtime.

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel, ConfigDict, Field

PROBLEM = "application/problem+json"
PROMETHEUS = "text/plain; version=0.0.4; charset=utf-8"
DOCS_ASSETS = "/docs-assets"

STATUS_TEXT = {
    400: "Malformed JSON (not JSON, truncated, not UTF-8)",
    401: "Missing or invalid API key (only when the server runs with API keys)",
    404: "Unknown session (or one of another key)",
    409: "Conflict: session id taken, no text encoder, another embedding space, or a server that keeps no map",
    413: "Body over max_body_bytes, or a render over render_memory_mb",
    422: "A bad field (first one in `field`, all in `errors`), or a list / text over its limit",
    429: "Too many sessions (--max-sessions)",
    503: "Draining, not ready, or the session's files are unavailable; retry",
    507: "Out of storage, or the session is over --session-memory-mb",
}


# -- the problem document (RFC 9457) ---------------------------------------------------------------
class FieldError(BaseModel):
    """One request-validation error of a 422."""
    loc: list[str] = Field(..., description="where: e.g. [\"body\", \"intrinsics\", \"fx\"]")
    field: str = Field(..., description="the dotted field name, e.g. intrinsics.fx")
    msg: str
    value: Any = Field(None, description="the value received (values JSON cannot hold echoed as strings)")


class Problem(BaseModel):
    """Every error answer: ``application/problem+json``."""
    model_config = ConfigDict(extra="allow")
    type: str = Field("about:blank")
    title: str
    status: int = Field(..., ge=400, le=599, description="the HTTP status, repeated")
    detail: str = ""
    code: str | None = Field(None, description="gRPC-style code: INVALID_ARGUMENT, NOT_FOUND, ...")
    field: str | None = Field(None, description="the (first) request field at fault")
    errors: list[FieldError] | None = Field(None, description="422 validation errors: every one")
    limit: str | None = Field(None, description="the setting a request is over, e.g. max_texts")
    limit_value: int | float | None = Field(None, description="that setting's value")


# -- answers -------------------------------------------------------------------------------------
class Open(BaseModel):
    model_config = ConfigDict(extra="allow")   # new fields may appear: clients ignore what they don't know


class SessionInfo(Open):
    session_id: str
    name: str
    state: str
    frames_received: int
    frames_processed: int
    frames_rejected: int
    keyframes: int
    last_seq: int = Field(..., description="the last frame applied and durable: the resume point (-1: none)")
    num_gaussians: int
    codebook_size: int
    semantic_memory_bytes: int
    memory_bytes: int = Field(..., description="the map's bytes (geometry + semantics, the engine's accounting)")
    resident_bytes: int = Field(0, description="what the map holds: its buffers at capacity (growth slack), "
                                "keyframe depth grids and search cache (>= memory_bytes)")
    query_view_bytes: int = Field(0, description="the query views' copies of the map: the current one and the spare "
                                  "refreshed in place, headroom included (0 while not queried)")
    query_view_refreshes: dict = Field(default_factory=dict, description="query view refreshes so far: 'full' copies, "
                                       "'incremental' ones (only the rows a keyframe changed) and their 'rows_copied'")
    gravity: list[float] | None = Field(None, description="the map's gravity direction in world coordinates (the "
                                        "session's option or the server's config; null: estimated from the map)")
    variant: str = Field("fast", description="the map's variant: fast (2D features) or full (adds 3D features)")
    map_config: dict[str, str] = Field(default_factory=dict, description="the map's semantic storage layout: "
                                       "codebook_dtype and semantic_weight_dtype (the session's option or the "
                                       "server's settings; empty for a mapper without a map, --mapper noop)")
    memory_cap_bytes: int | None
    memory_capped: bool = Field(..., description="resident_bytes + query_view_bytes is over memory_cap_bytes: "
                                "frames are refused")
    embedding_space: str | None
    depth_source: str = Field("", description="the map's depth source (sensor, mvs, completion, supplied, auto); "
                              "empty for a mapper without one (--mapper noop)")
    frames_per_s: float
    queue_depth: int
    last_error: str | None
    created: float = Field(..., description="Unix time, seconds")
    durable: bool
    snapshot_seq: int
    recovery: dict[str, Any]
    map: dict[str, Any] = Field(..., description="engine statistics")
    query_cache_bytes: int = 0


class SessionList(Open):
    sessions: list[SessionInfo]


class SnapshotInfo(Open):
    session_id: str
    path: str
    bytes: int
    frames_processed: int
    applied_seq: int = Field(..., description="the last frame the snapshot holds")


class Hit(Open):
    index: int
    xyz: list[float] = Field(..., min_length=3, max_length=3)
    score: float


class Box(Open):
    min: list[float] = Field(..., min_length=3, max_length=3)
    max: list[float] = Field(..., min_length=3, max_length=3)
    center: list[float] = Field(..., min_length=3, max_length=3)
    score: float = Field(..., description="mean score of the region's Gaussians")
    count: int


class QueryResult(Open):
    text: str | None
    top: list[Hit]
    boxes: list[Box]
    max_score: float


class QueryAnswer(Open):
    session_id: str
    num_gaussians: int
    queries: list[QueryResult]
    query_ms: float
    timings_ms: dict[str, float]


class SegmentAnswer(Open):
    session_id: str
    classes: list[str]
    counts: dict[str, int]
    unlabelled: int
    num_gaussians: int
    query_ms: float
    labels: list[int] | None = Field(None, description="with labels=true: per Gaussian, -1 = none "
                                     "(msgpack: <i4 bytes)")
    confidence: list[float] | None = Field(None, description="with labels=true (msgpack: <f4 bytes)")


class Health(Open):
    status: str


class Ready(Open):
    status: str
    sessions: int


BINARY = {"schema": {"type": "string", "format": "binary"}}


def problems(*statuses: int) -> dict:
    """``responses`` entries: each status answers a :class:`Problem`."""
    return {s: {"description": STATUS_TEXT[s],
                "content": {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}}} for s in statuses}


def answers(model: type[BaseModel] | None, *statuses: int, status: int = 200, content: dict | None = None,
            description: str = "") -> dict:
    """``responses`` of a route: ``model`` (JSON) or ``content`` (media type -> schema) at ``status``,
    and a problem document at each error status."""
    ok: dict = {"description": description or "OK"}
    if model is not None:
        ok["model"] = model
    if content is not None:
        ok["content"] = content
    return {status: ok} | problems(*statuses)


def _operations(doc: dict):
    for item in doc.get("paths", {}).values():
        for method, op in item.items():
            if method in ("get", "post", "put", "delete", "patch"):
                yield op


def finish(doc: dict) -> dict:
    """FastAPI's document -> the one the server keeps to: problems, bearer auth, no unused schemas."""
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    extra = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas.update(extra.pop("$defs", {}))
    schemas["Problem"] = extra
    doc["components"]["securitySchemes"] = {"bearerAuth": {
        "type": "http", "scheme": "bearer",
        "description": "Needed only when the server runs with --api-keys / --api-keys-file: then "
                       "`Authorization: Bearer <key>`. Without keys every route is open.",
    }}
    for op in _operations(doc):
        params = op.get("parameters", [])
        had_auth = any(p.get("in") == "header" and p.get("name") == "authorization" for p in params)
        params = [p for p in params if not (p.get("in") == "header" and p.get("name") == "authorization")]
        if params:
            op["parameters"] = params
        else:
            op.pop("parameters", None)
        if had_auth:
            op["security"] = [{"bearerAuth": []}, {}]   # {}: no key, on a server without API keys
        for resp in op.get("responses", {}).values():  # a 422 FastAPI added itself, on a route that did not say
            for media, body in list(resp.get("content", {}).items()):
                if body.get("schema", {}).get("$ref", "").endswith("/HTTPValidationError"):
                    del resp["content"][media]
                    resp["content"][PROBLEM] = {"schema": {"$ref": "#/components/schemas/Problem"}}
    _link_session_routes(doc)
    metrics = doc.get("paths", {}).get("/metrics", {}).get("get")
    if metrics is not None:
        metrics["responses"]["200"]["content"] = {PROMETHEUS: {"schema": {"type": "string"}}}
        metrics["security"] = [{"bearerAuth": []}, {}]
    return doc


def _link_session_routes(doc: dict) -> None:
    """OpenAPI links from the session a create (and a get) answers to every route of ``{sid}``: how a
    generator chains create -> query / render / export / snapshot / delete (schemathesis' stateful phase)."""
    paths = doc.get("paths", {})
    targets = {}
    for path, item in paths.items():
        if "{sid}" not in path:
            continue
        for method, op in item.items():
            if method in ("get", "post", "delete") and op.get("operationId"):
                targets[op["operationId"]] = {"operationId": op["operationId"],
                                              "parameters": {"path.sid": "$response.body#/session_id"}}
    for path, method, status in (("/v1/sessions", "post", "201"), ("/v1/sessions/{sid}", "get", "200")):
        response = paths.get(path, {}).get(method, {}).get("responses", {}).get(status)
        if response is not None:
            response["links"] = {name: link for name, link in sorted(targets.items())}


def install(app: FastAPI) -> None:
    """The finished document at ``/openapi.json``, Swagger UI at ``/docs`` and ReDoc at ``/redoc`` from local
    files (Swagger UI 5: the 4.x of other bundles cannot show an OpenAPI 3.1 document)."""
    from fastapi.staticfiles import StaticFiles

    def openapi() -> dict:
        if app.openapi_schema is None:   # built once, after every route is installed (the viewer's too)
            app.openapi_schema = finish(get_openapi(title=app.title, version=app.version,
                                                    description=app.description, routes=app.routes))
        return app.openapi_schema

    app.openapi = openapi
    try:
        import fastapi_offline
    except ImportError:   # the pages need the package; the document does not
        return
    from pathlib import Path

    app.mount(DOCS_ASSETS, StaticFiles(directory=Path(fastapi_offline.__file__).with_name("static")),
              name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    def docs():
        return get_swagger_ui_html(openapi_url="/openapi.json", title=f"{app.title} API",
                                   swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
                                   swagger_favicon_url=f"{DOCS_ASSETS}/favicon.png")

    @app.get("/redoc", include_in_schema=False)
    def redoc():
        return get_redoc_html(openapi_url="/openapi.json", title=f"{app.title} API",
                              redoc_js_url=f"{DOCS_ASSETS}/redoc.standalone.js",
                              redoc_favicon_url=f"{DOCS_ASSETS}/favicon.png", with_google_fonts=False)
