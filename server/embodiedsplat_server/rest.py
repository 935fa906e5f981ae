"""REST front end (FastAPI, pydantic v2): sessions, query, segment, export, snapshot, health, metrics.

No ``from __future__ import annotations`` here: FastAPI resolves the dependency aliases defined
inside :func:`create_app` at runtime.
"""


import asyncio
import concurrent.futures as cf
import json
import logging
import threading
import time
import weakref
from pathlib import Path
from typing import Annotated, Literal

import msgpack
import torch
from fastapi import Depends, FastAPI, Header, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Route

from embodiedsplat.errors import EmbeddingSpaceError, EmbodiedSplatError
from embodiedsplat.search import BOX_MAX_POINTS, boxes_of_points, candidate_count

from .answer_cache import AnswerCache, request_key
from .auth import ApiKeys
from .batching import QueryBatcher
from .embeddings import query_embeddings
from .openapi_doc import (
    BINARY,
    PROMETHEUS,
    Health,
    QueryAnswer,
    Ready,
    SegmentAnswer,
    SessionInfo,
    SessionList,
    SnapshotInfo,
    answers,
    install,
)
from .quotas import RateLimited
from .render_api import add_render_route
from .sessions import ServiceError, Session, SessionManager
from .validation import (
    BodyLimit,
    BodyTooLarge,
    LimitExceeded,
    check_create,
    check_map_config,
    check_rows,
    check_text,
    check_texts,
    problem_bytes,
)

try:
    import orjson
except ImportError:  # pragma: no cover - the server extra installs it
    orjson = None

log = logging.getLogger("embodiedsplat.server")
PROBLEM = "application/problem+json"
MSGPACK = "application/vnd.msgpack"
MAX_PENDING_VOCABULARIES = 4   # session vocabularies queued for the encoder at most (429 beyond)
QUERY_THREADS = 40             # /query requests handled at once at most (each waits for its batch in a thread);
                               # the others wait on the event loop for a free thread (anyio's default limit)


def problem(status: int, title: str, detail: str = "", **extra) -> Response:
    """An RFC 9457 problem document (values JSON cannot hold, NaN or lone surrogates echoed from the
    request, are written as escaped strings: an error answer must never fail itself)."""
    body = {"type": "about:blank", "title": title, "status": status, "detail": detail, **extra}
    return Response(problem_bytes(body), status_code=status, media_type=PROBLEM)


def json_response(content: dict) -> Response:
    """``content`` (plain JSON types) as an application/json response: by orjson when it is installed (the
    ``server`` extra; ~15x less CPU than ``json.dumps`` for a query answer), else as ``JSONResponse`` writes
    it. The two parse to the same values; orjson writes exponents unpadded (``1e-5``, not ``1e-05``) and a
    NaN or infinity as null (``JSONResponse`` refuses them); numpy scalars are written as numbers (``json``
    writes a numpy float64 too, as a float subclass)."""
    if orjson is None:
        return JSONResponse(content)
    return Response(orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY), media_type="application/json")


def malformed_json(detail: str) -> Response:
    """The one answer to a body that is not JSON (bad syntax or not UTF-8), on every route."""
    return problem(400, "Malformed JSON", f"body: {detail}", code="INVALID_ARGUMENT", field="body")


# Request models refuse NaN / inf numbers (JSON has no such values; pydantic accepts them by default).
class CreateSession(BaseModel):
    model_config = ConfigDict(allow_inf_nan=False)
    session_id: str = Field("", description="optional id ([A-Za-z0-9_-]{1,64}, matched in full); generated when empty")
    name: str = Field("", description="free text, at most 256 characters, no control characters")
    depth_source: str = Field("", description="where keyframes get their depth: sensor | mvs | completion | "
                              "supplied | auto; empty: the server's default (auto: sensor for frames with depth, "
                              "mvs for colour-only frames)")
    variant: Literal["fast", "full"] = Field("fast", description="EmbodiedSplat-fast (2D features) or the full "
                                             "variant (adds 3D features: query / segment with features=3d|ensemble)")
    vocabulary: list[str] | None = Field(None, description="query prompts to encode now, in the background (at most "
                                         "--max-texts): their first text queries skip the text encoder")
    gravity: list[float] | None = Field(None, min_length=3, max_length=3,
                                        description="direction of gravity in world coordinates [gx, gy, gz] (e.g. from "
                                        "the agent's IMU; any length, not all zero) for the structure prior: floor, "
                                        "walls, support surfaces; none: estimated from the map")
    map_config: dict[str, str] | None = Field(
        None, description="the map's semantic storage layout, NAME: VALUE overrides of the server's "
        "(--codebook-dtype, --semantic-weight-dtype): codebook_dtype float32 | float16 | int8 .. int12, "
        "semantic_weight_dtype float32 | float16 | uint8; e.g. {\"codebook_dtype\": \"int11\", "
        "\"semantic_weight_dtype\": \"uint8\"} (the compact layout); other fields are refused (422)")

    @model_validator(mode="after")
    def gravity_not_zero(self):
        if self.gravity is not None and not any(abs(v) > 1e-9 for v in self.gravity):
            raise ValueError(f"gravity: got {self.gravity}, expected a direction (3 finite numbers, not all zero)")
        return self


class QueryRequest(BaseModel):
    model_config = ConfigDict(allow_inf_nan=False)
    text: str | None = None
    texts: list[str] | None = Field(None, min_length=1, description="at most --max-texts (256) strings")
    embedding: list[float] | list[list[float]] | None = Field(None, description="[D] or [Q, D] raw query vector(s)")
    top_k: int = Field(10, ge=0, le=10_000)
    boxes: int = Field(3, ge=0, le=50, description="boxes of the best-matching regions per query")
    features: Literal["2d", "3d", "ensemble"] = Field("2d", description="scores from the 2D field, the 3D features "
                                                       "or their ensemble (3d / ensemble: full-variant sessions)")

    @model_validator(mode="after")
    def one_source(self):
        given = [x is not None for x in (self.text, self.texts, self.embedding)]
        if sum(given) != 1:
            raise ValueError("give exactly one of text, texts, embedding")
        return self


def parse_body(model: type[BaseModel], raw: bytes) -> BaseModel:
    """``raw`` JSON bytes -> ``model`` in one pydantic-core pass (parse and validate, ~10x faster than
    ``json.loads`` + validation for a 512-float embedding); errors as FastAPI reports a bad body."""
    if not raw.strip():  # as FastAPI answers its other routes: a missing body, not malformed JSON
        raise RequestValidationError([{"type": "missing", "loc": ("body",), "msg": "Field required", "input": None}])
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        if not any(e["type"] == "json_invalid" for e in exc.errors()):
            raise _as_request_error(exc) from None
        try:  # pydantic-core refuses lone-surrogate escapes the other routes' json.loads reads: one answer
            obj = json.loads(raw)
        except ValueError:
            raise _as_request_error(exc) from None
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        raise _as_request_error(exc) from None


def _as_request_error(exc: ValidationError) -> RequestValidationError:
    return RequestValidationError([dict(e, loc=("body", *e.get("loc", ()))) for e in exc.errors(include_url=False)])


def json_body(model: type[BaseModel]) -> dict:
    """``openapi_extra`` documenting ``model`` as the JSON body of a route that reads the raw body."""
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": model.model_json_schema()}}}}


class SegmentRequest(BaseModel):
    model_config = ConfigDict(allow_inf_nan=False)
    classes: list[str] | None = Field(None, min_length=1, description="at most --max-classes (1024) names")
    embeddings: list[list[float]] | None = Field(None, description="[C, D] class vectors instead of names "
                                                 "(at most --max-embedding-rows rows)")
    labels: bool = Field(False, description="also return per-Gaussian labels (-1 = none) and confidence")
    features: Literal["2d", "3d", "ensemble"] = Field("2d", description="classify with the 2D field, the 3D features "
                                                       "or their ensemble (3d / ensemble: full-variant sessions)")

    @model_validator(mode="after")
    def one_source(self):
        if (self.classes is None) == (self.embeddings is None):
            raise ValueError("give exactly one of classes, embeddings")
        return self


def create_app(manager: SessionManager, metrics=None, ready=lambda: True) -> FastAPI:
    settings = manager.settings
    app = FastAPI(
        title="EmbodiedSplat", version="0.1.0",
        description="Online open-vocabulary 3D Gaussian semantic maps: sessions, text queries, segmentation, export. "
        "Every error is an RFC 9457 `application/problem+json` document (schema `Problem`). With API keys "
        "configured, the session routes need `Authorization: Bearer <key>`; without, they are open.",
        docs_url=None, redoc_url=None,   # /docs and /redoc from local files (openapi_doc.install), no CDN
    )
    install(app)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["*"],
                           allow_headers=["*"])

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        limit = {"limit": exc.limit, "limit_value": exc.limit_value} if isinstance(exc, LimitExceeded) else {}
        title = "Limit exceeded" if limit else exc.code.replace("_", " ").title()
        resp = problem(exc.http, title, exc.message, code=exc.code,
                       **({"field": exc.field} if exc.field else {}), **limit)
        if isinstance(exc, RateLimited):
            resp.headers["Retry-After"] = exc.retry_after
        return resp

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        if isinstance(exc, BodyTooLarge):
            return Response(problem_bytes(exc.problem), status_code=413, media_type=PROBLEM)
        if exc.status_code == 400 and isinstance(exc.__cause__, UnicodeDecodeError):  # FastAPI's body parsing
            return malformed_json(f"not UTF-8 ({exc.__cause__.reason} at byte {exc.__cause__.start})")
        return problem(exc.status_code, "HTTP error", str(exc.detail))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        bad_json = next((e for e in exc.errors() if e.get("type") == "json_invalid"), None)
        if bad_json is not None:
            ctx = bad_json.get("ctx") or {}
            return malformed_json(str(ctx.get("error") or bad_json.get("msg") or "invalid JSON"))
        errors = []
        for e in exc.errors():
            loc = [str(x) for x in e.get("loc", ())]
            field = ".".join(loc[1:] if loc[:1] == ["body"] else loc)
            value = e.get("input")
            shown = value if isinstance(value, (int, float, bool)) or value is None else (
                value[:80] if isinstance(value, str) else type(value).__name__)
            errors.append({"loc": loc, "field": field, "msg": e.get("msg", ""), "value": shown})
        detail = "; ".join(f"{e['field'] or 'body'}: {e['msg']} (got {e['value']!r})" for e in errors)
        return problem(422, "Invalid request", detail, code="INVALID_ARGUMENT",
                       field=errors[0]["field"] if errors else "", errors=errors)

    @app.exception_handler(EmbodiedSplatError)
    async def _engine(request: Request, exc: EmbodiedSplatError):
        status = 409 if isinstance(exc, EmbeddingSpaceError) else 422
        return problem(status, type(exc).__name__, str(exc))

    keys = ApiKeys.from_settings(settings)

    def bearer_key(authorization: str | None) -> str | None:
        """The presented key when it is accepted, else None."""
        key = authorization[7:] if authorization and authorization.startswith("Bearer ") else None
        return key if keys.check(key) else None

    async def api_key(authorization: Annotated[str | None, Header()] = None) -> str | None:
        # async: checked on the event loop, no thread-pool hop per request (it never blocks)
        if not keys.enabled:
            return None
        key = bearer_key(authorization)
        if key is None:
            raise ServiceError("UNAUTHENTICATED", 401, "missing or invalid API key (Authorization: Bearer <key>)")
        manager.rate_limiter.admit(key)   # RateLimited -> 429 + Retry-After
        return key

    Key = Annotated[str | None, Depends(api_key)]

    def session_of(sid: str, key: str | None) -> Session:
        return manager.get(sid, key)

    def map_of(sid: str, key: str | None) -> Session:
        """The session, refused with 409 when its mapper keeps no map (``--mapper noop``) to read."""
        s = manager.get(sid, key)
        if not hasattr(s.mapper, "gaussians"):
            raise ServiceError("FAILED_PRECONDITION", 409, "this server keeps no map (--mapper noop)")
        return s

    # -- sessions -----------------------------------------------------------------------------
    @app.post("/v1/sessions", status_code=201, tags=["sessions"], response_model=None,
              responses=answers(SessionInfo, 400, 401, 409, 413, 422, 429, 503, status=201, description="Created"))
    def create_session(body: CreateSession, key: Key) -> dict:
        check_create(body.session_id, body.name, body.depth_source)   # before anything exists
        map_config = check_map_config(body.map_config)
        if body.vocabulary:
            check_texts("vocabulary", body.vocabulary, settings, "max_texts")
            if manager.text_cache is None:
                raise ServiceError("FAILED_PRECONDITION", 409, "this server has no text encoder (--perception "
                                   "supplied): a vocabulary cannot be encoded", "vocabulary")
        if body.vocabulary:
            with vocab_lock:   # one encoder thread; a few vocabularies wait, more are refused
                if vocab_pending[0] >= MAX_PENDING_VOCABULARIES:
                    raise ServiceError("RESOURCE_EXHAUSTED", 429, f"{vocab_pending[0]} session vocabularies are being "
                                       "encoded; create the session again later, or without a vocabulary", "vocabulary")
                vocab_pending[0] += 1
        try:
            s = manager.create(body.session_id, body.name, key, body.depth_source, variant=body.variant,
                               gravity=body.gravity, map_config=map_config)
        except BaseException:
            if body.vocabulary:
                with vocab_lock:
                    vocab_pending[0] -= 1
            raise
        if body.vocabulary:   # queries that arrive meanwhile wait for this encoding of their text, not another
            vocab_pool.submit(prefetch, list(dict.fromkeys(body.vocabulary)))
        return s.info()

    vocab_lock = threading.Lock()
    vocab_pending = [0]
    vocab_pool = cf.ThreadPoolExecutor(1, thread_name_prefix="vocabulary")

    def prefetch(texts: list[str]) -> None:
        try:
            manager.text_cache.prefetch(texts)
        finally:
            with vocab_lock:
                vocab_pending[0] -= 1

    def session_info(s: Session) -> dict:
        b = batchers.get(s)
        return s.info() | {"query_cache_bytes": b.cache_bytes() if b is not None else 0}

    @app.get("/v1/sessions", tags=["sessions"], response_model=None, responses=answers(SessionList, 401, 422))
    def list_sessions(key: Key) -> dict:
        return {"sessions": [session_info(s) for s in manager.list(key)]}

    @app.get("/v1/sessions/{sid}", tags=["sessions"], response_model=None,
             responses=answers(SessionInfo, 401, 404, 422, 429, 503))
    def get_session(sid: str, key: Key) -> dict:
        return session_info(session_of(sid, key))

    @app.delete("/v1/sessions/{sid}", status_code=204, tags=["sessions"], response_class=Response,
                responses=answers(None, 401, 404, 422, 503, status=204, description="Deleted"))
    def delete_session(sid: str, key: Key) -> Response:
        manager.close(sid, key, snapshot=False)
        return Response(status_code=204)

    @app.post("/v1/sessions/{sid}/snapshot", tags=["sessions"], response_model=None,
              responses=answers(SnapshotInfo, 401, 404, 409, 422, 429, 503, 507))
    def snapshot(sid: str, key: Key) -> dict:
        s = session_of(sid, key)
        path = s.snapshot()   # returns once the snapshot is durable; never waits for the queue
        return {"session_id": sid, "path": str(path), "bytes": path.stat().st_size,
                "frames_processed": s.counters.frames_processed, "applied_seq": s.snapshot_seq}

    # -- semantics ----------------------------------------------------------------------------
    batchers: weakref.WeakKeyDictionary[Session, QueryBatcher] = weakref.WeakKeyDictionary()
    answer_caches: weakref.WeakKeyDictionary[Session, AnswerCache] = weakref.WeakKeyDictionary()
    batchers_lock = threading.Lock()

    def batcher_of(s: Session) -> QueryBatcher:
        with batchers_lock:
            b = batchers.get(s)
            if b is None:
                b = batchers[s] = QueryBatcher(s, use_index=settings.query_index,
                                               index_after_s=settings.query_index_after_s,
                                               yield_ms=settings.query_yield_ms, yield_depth=settings.query_yield_depth,
                                               workers_ingesting=settings.query_workers_ingesting or None,
                                               fill_ms=settings.query_batch_fill_ms)
                answer_caches[s] = AnswerCache(settings.query_answer_cache)
            return b

    def check_features(s: Session, features: str) -> None:
        if features != "2d" and getattr(getattr(s.mapper, "config", None), "variant", "fast") != "full":
            raise ServiceError("FAILED_PRECONDITION", 409, f"features={features!r} needs a session created with "
                               "variant 'full'", "features")

    def embed(texts: list[str] | None, vectors, s: Session) -> torch.Tensor:
        return query_embeddings(texts, vectors, s, manager.perception, manager.text_cache)

    @app.post("/v1/sessions/{sid}/query", tags=["semantics"], openapi_extra=json_body(QueryRequest),
              response_model=None, responses=answers(QueryAnswer, 400, 401, 404, 409, 413, 422, 429, 503))
    async def query(sid: str, request: Request, key: Key) -> Response:
        """The best-matching Gaussians and region boxes of a text / texts / raw embedding(s)."""
        # the raw body, parsed off the event loop in one pass (the loop serves every connection)
        raw = await request.body()
        # a plain executor: half the CPU of starlette's run_in_threadpool (anyio's worker queue) per request
        return await asyncio.get_running_loop().run_in_executor(query_pool, run_query, sid, raw, key)

    query_pool = cf.ThreadPoolExecutor(QUERY_THREADS, thread_name_prefix="rest-query")

    async def serve_query(request: Request) -> Response:
        """/query as a plain starlette route, served ahead of the documented FastAPI route above (whose OpenAPI
        entry stays): the same handler, the same API-key check first, the same exception handlers (starlette's
        ExceptionMiddleware), without FastAPI's per-request dependency resolution (~100 us of CPU a query)."""
        key = await api_key(request.headers.get("authorization"))
        return await query(request.path_params["sid"], request, key)

    app.router.routes.insert(0, Route("/v1/sessions/{sid}/query", serve_query, methods=["POST"]))

    def run_query(sid: str, raw: bytes, key: str | None) -> Response:
        t0 = time.perf_counter()
        body = parse_body(QueryRequest, raw)
        s = map_of(sid, key)
        texts = [body.text] if body.text is not None else body.texts
        if body.text is not None:
            check_text("text", body.text, settings)
        elif texts is not None:
            check_texts("texts", texts, settings, "max_texts")
        else:
            check_rows("embedding", body.embedding, settings)
        t_parse = time.perf_counter()
        emb = embed(texts, body.embedding, s)
        t_embed = time.perf_counter()
        dim = getattr(s.mapper, "feature_dim", None)
        if dim and emb.shape[-1] != dim:  # named here: the batch would report its own [Q, D]
            raise EmbeddingSpaceError(f"query embeddings: got shape {tuple(emb.shape)}, expected [Q, {dim}] or [{dim}] "
                                      f"(the map's feature dimension)")
        single = emb.ndim == 1
        emb = emb[None] if single else emb
        check_features(s, body.features)
        batcher = batcher_of(s)
        kept = answer_caches[s]
        # the same request on the same map revision has the same answer (answer_cache.py): no search
        # only the view's revision is kept: a request that held the view while it waits for its batch would keep
        # that buffer from being refreshed in place at the next keyframes (a full copy of the map instead)
        view = s.query_view() if body.features == "2d" and kept.capacity else None
        revision = None if view is None else view.revision
        del view
        request = request_key(emb.numpy(), texts, body.top_k, body.boxes) if revision is not None else None
        hit = kept.get(revision, request) if revision is not None else None
        if hit is not None:
            m, out = hit
            timings = {"parse": round((t_parse - t0) * 1e3, 3), "embed": round((t_embed - t_parse) * 1e3, 3),
                       "answer_cached": 1}
            return query_response(sid, m, out, timings, t0)
        # one scoring pass with the session's other pending queries; the rows each needs come back ranked
        job = batcher.run(emb, max(body.top_k, BOX_MAX_POINTS if body.boxes > 0 else 0, 1), body.features)
        if job.error is not None:
            raise job.error
        t1 = time.perf_counter()
        m = job.num_gaussians
        n = min(body.top_k, m)
        out = []
        for q in range(emb.shape[0]):  # outside the lock: answers from the gathered rows only
            val, idx, xyz = job.vals[q], job.rows[q], job.xyz[q]
            k_box = candidate_count(int(job.n_pos[q])) if body.boxes > 0 else 0
            out.append({
                "text": texts[q] if texts else None,
                "top": [{"index": i, "xyz": [round(c, 5) for c in p], "score": v}   # tolist: Python numbers at once
                        for i, p, v in zip(idx[:n].tolist(), xyz[:n].tolist(), val[:n].tolist(), strict=True)],
                "boxes": boxes_of_points(xyz[:k_box], val[:k_box], body.boxes),
                "max_score": float(val[0]) if len(val) else 0.0,
            })
        if request is not None and job.revision is not None:
            kept.put(job.revision, request, (m, out), emb.shape[0] * (body.top_k + 1))
        timings = {"parse": round((t_parse - t0) * 1e3, 3), "embed": round((t_embed - t_parse) * 1e3, 3),
                   **job.timings_ms, "answer": round((time.perf_counter() - t1) * 1e3, 3), "answer_cached": 0}
        return query_response(sid, m, out, timings, t0)

    def query_response(sid: str, m: int, out: list, timings: dict, t0: float) -> Response:
        ms = (time.perf_counter() - t0) * 1e3
        if metrics is not None:
            metrics.query.labels("query").observe(ms)
        # a ready response: plain JSON types, no jsonable_encoder walk (GIL time shared by all requests)
        return json_response({"session_id": sid, "num_gaussians": m, "queries": out, "query_ms": ms,
                              "timings_ms": timings})

    @app.post("/v1/sessions/{sid}/segment", tags=["semantics"], responses=answers(
        SegmentAnswer, 400, 401, 404, 409, 413, 422, 429, 503, content={MSGPACK: BINARY},
        description="JSON, or msgpack (labels / confidence as <i4 / <f4 bytes) with Accept: application/vnd.msgpack"))
    def segment(sid: str, body: SegmentRequest, key: Key, accept: Annotated[str | None, Header()] = None):
        t0 = time.perf_counter()
        s = map_of(sid, key)
        if body.classes is not None:
            check_texts("classes", body.classes, settings, "max_classes")
        else:
            check_rows("embeddings", body.embeddings, settings)
        emb = embed(body.classes, body.embeddings, s)
        check_features(s, body.features)
        feats = {} if body.features == "2d" else {"features": body.features}
        with s.lock:
            labels, conf = s.mapper.classify(emb.to(s.mapper.gaussians().means.device), **feats)
        labels = labels.cpu().to(torch.int64)
        C = emb.shape[0]
        counts = torch.bincount(labels[labels >= 0], minlength=C).tolist()
        names = body.classes or [str(i) for i in range(C)]
        ms = (time.perf_counter() - t0) * 1e3
        if metrics is not None:
            metrics.query.labels("segment").observe(ms)
        out = {"session_id": sid, "classes": names, "counts": dict(zip(names, counts, strict=True)),
               "unlabelled": int((labels < 0).sum()), "num_gaussians": int(labels.shape[0]), "query_ms": ms}
        want_msgpack = accept is not None and MSGPACK in accept
        if body.labels:
            lab = labels.to(torch.int32).numpy().astype("<i4")
            cf = conf.cpu().float().numpy().astype("<f4")
            if want_msgpack:
                out |= {"labels": lab.tobytes(), "confidence": cf.tobytes()}
            else:
                out |= {"labels": lab.tolist(), "confidence": cf.round(5).tolist()}
        if want_msgpack:
            return Response(msgpack.packb(out), media_type=MSGPACK)
        return out

    add_render_route(app, manager, session_of, embed, Key, metrics)

    # -- export -------------------------------------------------------------------------------
    @app.get("/v1/sessions/{sid}/export", tags=["export"], response_class=FileResponse, responses=answers(
        None, 401, 404, 409, 422, 429, 503, 507, content={"application/octet-stream": BINARY, "application/zip": BINARY},
        description="ply / splat: application/octet-stream; zip: application/zip (Range requests supported)"))
    def export(
        sid: str, key: Key, format: Annotated[str, Query(pattern="^(ply|splat|zip)$")] = "ply",
        semantics: Annotated[bool, Query(description="PLY: add confidence, sem_idx_*, sem_w_* (zip: always)")] = False,
        sh_degree: Annotated[int, Query(ge=0, le=3, description="PLY: zero f_rest up to this SH degree")] = 0,
    ):
        from starlette.background import BackgroundTask

        from .exports import build_export

        out = build_export(session_of(sid, key), sid, Path(settings.export_dir), format, semantics, sh_degree)
        # each export is its own file, removed once sent (a leftover from a dropped client is swept later)
        return FileResponse(out.path, media_type=out.media_type, filename=out.filename,
                            headers={"X-Codebook-Size": str(out.codebook_size)},
                            background=BackgroundTask(out.path.unlink, missing_ok=True))

    # -- operations ---------------------------------------------------------------------------
    @app.get("/healthz", tags=["operations"], response_model=None, responses=answers(Health))
    def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", tags=["operations"], responses=answers(Ready, 503))
    def readyz():
        if manager.draining or not ready():
            return problem(503, "Not ready", "draining" if manager.draining else "starting")
        return {"status": "ready", "sessions": len(manager.sessions)}

    @app.get("/metrics", tags=["operations"], response_class=Response,
             responses={200: {"description": "Prometheus text", "content": {PROMETHEUS: {"schema": {"type": "string"}}}}})
    def metrics_endpoint(authorization: Annotated[str | None, Header()] = None) -> Response:
        """Prometheus text. With API keys, per-session series only for the sessions of the key presented
        (none without a key: aggregates only, no session ids)."""
        from prometheus_client import CONTENT_TYPE_LATEST

        if metrics is None:
            return Response(b"", media_type=CONTENT_TYPE_LATEST)
        if keys.enabled:
            key = bearer_key(authorization)
            sessions = manager.list(key) if key is not None else []
        else:
            sessions = manager.list(None)
        return Response(metrics.render(sessions), media_type=CONTENT_TYPE_LATEST)

    return app
