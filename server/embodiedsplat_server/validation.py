"""Service-side input checks shared by REST and gRPC: user strings, list caps and request budgets.

Frame numbers (pose, intrinsics, depth scale, image sizes) are checked by the engine
(:mod:`embodiedsplat.frame`), the one place that rejects bad frames; this module holds what only
the service knows: the configured limits (:class:`~.settings.Settings`), ids and names, and the
problem documents that name a limit and its value.
"""

from __future__ import annotations

import json
import math
import re
import unicodedata

from starlette.exceptions import HTTPException as StarletteHTTPException

from embodiedsplat.config import CODEBOOK_DTYPES, SEMANTIC_WEIGHT_DTYPES

from .errors import ServiceError
from .settings import Settings

SESSION_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")   # always with fullmatch: "$" of re.match accepts "abc\n"
MAX_NAME_CHARS = 256


class LimitExceeded(ServiceError):
    """A request is over one of the configured limits; ``limit`` names the setting, ``limit_value`` its value."""

    def __init__(self, field: str, message: str, limit: str, value, http: int = 422):
        super().__init__("INVALID_ARGUMENT", http, f"{field}: {message} (limit {limit} = {value})", field)
        self.limit, self.limit_value = limit, value


def invalid(field: str, message: str) -> ServiceError:
    return ServiceError("INVALID_ARGUMENT", 422, f"{field}: {message}", field)


def check_utf8(field: str, value: str) -> str:
    """``value`` encodes as UTF-8 (JSON's ``"\\ud800"`` escapes decode to lone surrogates, which do not)."""
    if not isinstance(value, str):
        raise invalid(field, f"got {type(value).__name__}, expected a string")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise invalid(field, f"character {exc.start} is a lone surrogate ({value[exc.start]!r}), expected valid "
                             "UTF-8 text") from None
    return value


def check_text(field: str, value: str, settings: Settings) -> str:
    """A query / class text: valid UTF-8, at most ``max_text_chars``, no NUL."""
    check_utf8(field, value)
    if len(value) > settings.max_text_chars:
        raise LimitExceeded(field, f"got {len(value)} characters", "max_text_chars", settings.max_text_chars)
    if "\x00" in value:
        raise invalid(field, "contains a NUL character")
    return value


def check_texts(field: str, values: list[str], settings: Settings, limit: str) -> list[str]:
    """A list of texts capped by the setting named ``limit`` (``max_texts`` or ``max_classes``)."""
    cap = getattr(settings, limit)
    if len(values) > cap:
        raise LimitExceeded(field, f"got {len(values)} strings", limit, cap)
    for i, v in enumerate(values):
        check_text(f"{field}[{i}]", v, settings)
    return values


def check_rows(field: str, rows, settings: Settings) -> None:
    """[Q, D] vectors: at most ``max_embedding_rows`` rows (a flat [D] vector is one row)."""
    n = len(rows) if rows and isinstance(rows[0], list) else 1
    if n > settings.max_embedding_rows:
        raise LimitExceeded(field, f"got {n} rows", "max_embedding_rows", settings.max_embedding_rows)


def check_session_id(sid: str) -> str:
    """"" (the server picks one) or ``[A-Za-z0-9_-]{1,64}`` matched in full."""
    if sid and (not isinstance(sid, str) or not SESSION_ID.fullmatch(sid)):
        raise invalid("session_id", f"got {sid!r}, expected [A-Za-z0-9_-]{{1,64}} (or empty to get a generated id)")
    return sid


def check_name(name: str) -> str:
    """A session name: valid UTF-8, at most :data:`MAX_NAME_CHARS`, no control characters."""
    check_utf8("name", name)
    if len(name) > MAX_NAME_CHARS:
        raise LimitExceeded("name", f"got {len(name)} characters", "max_name_chars", MAX_NAME_CHARS)
    bad = next((c for c in name if unicodedata.category(c) == "Cc"), None)
    if bad is not None:
        raise invalid("name", f"contains the control character {bad!r}, expected printable text")
    return name


def check_create(sid: str, name: str, depth_source: str = "") -> None:
    """Arguments of CreateSession (REST and gRPC), checked before anything is created."""
    check_session_id(sid)
    check_name(name)
    check_depth_source(depth_source)


VARIANTS = ("fast", "full")


def check_variant(name: str) -> str:
    """A map variant: "fast" or "full"; "" (gRPC's unset string) is "fast"."""
    if name == "":
        return "fast"
    if not isinstance(name, str) or name not in VARIANTS:
        shown = name[:64] if isinstance(name, str) else name
        raise invalid("variant", f"got {shown!r}, expected one of {', '.join(VARIANTS)} (or empty)")
    return name


def check_gravity(values) -> list[float] | None:
    """A gravity direction: 3 finite numbers, not all (near) zero; empty or None: none (estimated from the map)."""
    if values is None or len(values) == 0:
        return None
    if len(values) != 3:
        raise invalid("gravity", f"got {min(len(values), 10_000)}{'+' if len(values) > 10_000 else ''} values, "
                                 "expected 3 ([gx, gy, gz]) or none")
    out = [float(v) for v in values]
    if not all(math.isfinite(v) for v in out):
        raise invalid("gravity", f"got {out}, expected 3 finite numbers")
    if not any(abs(v) > 1e-9 for v in out):
        raise invalid("gravity", f"got {out}, expected a direction (3 finite numbers, not all zero)")
    return out


SESSION_MAP_CONFIG = {"codebook_dtype": CODEBOOK_DTYPES, "semantic_weight_dtype": SEMANTIC_WEIGHT_DTYPES}
"""The MapConfig fields a session may choose at CreateSession (``map_config``), with their allowed values: the
semantic storage layout (docs/service.md "Semantic storage layout"). Either value of either field builds a map
that every request path serves; the rest of the config is the server's (its settings and the engine's defaults)."""


def check_map_config(values) -> dict[str, str]:
    """CreateSession ``map_config``: NAME -> VALUE overrides of the fields in :data:`SESSION_MAP_CONFIG`
    (None or empty: none, the server's layout). An error names ``map_config.<NAME>``, the value and what
    was expected."""
    if not values:
        return {}
    if not isinstance(values, dict):
        raise invalid("map_config", f"got {type(values).__name__}, expected an object of NAME: VALUE strings")
    unknown = next((name for name in values if name not in SESSION_MAP_CONFIG), None)   # one pass, however many
    if unknown is not None:
        shown = unknown[:64] if isinstance(unknown, str) else unknown
        raise invalid(f"map_config.{shown}", f"a session cannot choose {shown!r}, expected one of "
                      f"{', '.join(SESSION_MAP_CONFIG)}")
    out = {}
    for name in sorted(values):
        value, allowed = values[name], SESSION_MAP_CONFIG[name]
        if not isinstance(value, str) or value not in allowed:
            got = value[:64] if isinstance(value, str) else value
            raise invalid(f"map_config.{name}", f"got {got!r}, expected one of {', '.join(allowed)}")
        out[name] = value
    return out


def check_depth_source(name: str) -> str:
    """"" (the server's default) or a depth source the engine knows (``embodiedsplat.depth``)."""
    if name == "":
        return name
    from embodiedsplat.depth import AUTO, available_depth_sources

    known = [AUTO, *available_depth_sources()]
    if not isinstance(name, str) or name not in known:
        shown = name[:64] if isinstance(name, str) else name
        raise invalid("depth_source", f"got {shown!r}, expected one of {', '.join(known)} (or empty)")
    return name


def render_bytes(width: int, height: int, classes: int, topk: int) -> int:
    """Peak bytes of a semantic render: the [H, W, C] float32 result and one gathered [H, W, C] rank
    (the renderer accumulates the top-k ranks one at a time), plus the [H, W, k] ids (int64) and the raw
    and renormalised weights (float32). 256 x 256, C = 1024, k = 5: 517 MiB; measured 522 MiB."""
    return 4 * width * height * (2 * max(classes, 1) + 4 * topk)


def check_render_budget(width: int, height: int, classes: int, topk: int, settings: Settings) -> None:
    need = render_bytes(width, height, classes, topk)
    budget = int(settings.render_memory_mb * 2**20)
    if need > budget:
        raise LimitExceeded(
            "classes" if classes > 1 else "width",
            f"{width} x {height} pixels x {max(classes, 1)} classes x top-{topk} needs about {need / 2**20:.0f} MiB "
            f"(4 B x W x H x (2 C + 4 k)); render fewer pixels, classes or a smaller topk",
            "render_memory_mb", settings.render_memory_mb, http=413)


def json_safe(value):
    """``value`` with what JSON cannot hold replaced: NaN / inf as strings, lone surrogates escaped."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, str):
        return value.encode("utf-8", "backslashreplace").decode("utf-8")
    if isinstance(value, dict):
        return {json_safe(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def problem_bytes(body: dict) -> bytes:
    """A problem document as JSON bytes; never raises on the caller's values."""
    return json.dumps(json_safe(body), allow_nan=False, separators=(",", ":")).encode()


class BodyLimit:
    """ASGI middleware: request bodies over ``max_bytes`` get 413 at once (Content-Length), or as soon as
    the streamed body passes the limit (chunked), before the application parses anything."""

    def __init__(self, app, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    def _problem(self, got: str) -> dict:
        return {"type": "about:blank", "title": "Content Too Large", "status": 413, "code": "INVALID_ARGUMENT",
                "detail": f"body: {got} bytes, the limit is {self.max_bytes} (limit max_body_bytes)",
                "field": "body", "limit": "max_body_bytes", "limit_value": self.max_bytes}

    async def _send_problem(self, send, got: str) -> None:
        body = problem_bytes(self._problem(got))
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/problem+json"),
                                (b"content-length", str(len(body)).encode()), (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = next((v for k, v in scope.get("headers", ()) if k == b"content-length"), None)
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            return await self._send_problem(send, length.decode())
        seen = 0
        started = False

        async def limited_receive():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLarge(self._problem(f"more than {seen - 1}"))
            return message

        async def tracking_send(message):
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge as exc:   # only where no handler answered it (the app's handler normally does)
            if started:
                raise
            body = problem_bytes(exc.problem)
            await send({"type": "http.response.start", "status": 413,
                        "headers": [(b"content-type", b"application/problem+json"),
                                    (b"content-length", str(len(body)).encode())]})
            await send({"type": "http.response.body", "body": body})


class BodyTooLarge(StarletteHTTPException):
    """Raised by the body reader past the limit. An HTTPException so that FastAPI's own body parsing
    passes it on (it turns other errors into 400) to the app's handler, which answers :attr:`problem`."""

    def __init__(self, problem: dict):
        super().__init__(413, problem["detail"])
        self.problem = problem
