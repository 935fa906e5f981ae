"""``POST /v1/sessions/{id}/render``: colour, depth, text heatmap and label images of a session's map.

The map is read under the session lock only long enough to copy the Gaussians it needs and to
score them (text similarity / class probabilities); the rasterization itself runs outside the
lock in FastAPI's thread pool (never on the event loop), at most ``--render-threads`` at once, so
ingest goes on while a view renders. Encodings (see docs/service.md, "Render"):

- ``rgb``: 8-bit RGB PNG.
- ``depth``: 16-bit grey PNG, millimetres (0 = no depth: accumulated opacity < ``min_alpha``).
- ``heatmap``: 8-bit RGB PNG, the Turbo colour map of the rendered score (supp. B.2: per pixel the
  top-k Gaussians by rendering weight, weights renormalised) over ``score_range`` (default: the 2nd..98th
  percentile of the covered pixels' scores, see :func:`heatmap_range`; the range used is in
  ``X-Score-Min`` / ``X-Score-Max``, where it came from in ``X-Score-Range``); uncovered = black.
- ``labels``: 8-bit (<= 254 classes) or 16-bit grey PNG of class indices: 0 = none / background,
  class i of the request -> i + 1.

``Accept: application/x-npy`` returns the raw array instead (``np.load``-able), and
``Accept: application/vnd.msgpack`` a map with the raw bytes and their dtype / shape.
"""

# No ``from __future__ import annotations``: FastAPI reads these annotations at runtime.

import io
import threading
import time
from typing import Annotated, Literal

import msgpack
import numpy as np
import torch
from fastapi import FastAPI, Header
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field

from embodiedsplat.errors import FrameError
from embodiedsplat.frame import Intrinsics, check_intrinsics, check_pose

from .openapi_doc import BINARY, answers
from .sessions import ServiceError, Session
from .settings import Settings
from .validation import check_render_budget, check_rows, check_text, check_texts

MAX_SIDE = 4096
NPY = "application/x-npy"
MSGPACK = "application/vnd.msgpack"
PNG = "image/png"
Mode = Literal["rgb", "depth", "heatmap", "labels"]

# Turbo (Google, 2019), polynomial fit by its author: x in [0, 1] -> RGB in [0, 1]; degree 0..5.
_TURBO = np.array([
    [0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943],
    [0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604],
    [0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973],
])


def turbo(x: np.ndarray) -> np.ndarray:
    """[...] float in [0, 1] -> [..., 3] uint8 Turbo colours (dark blue -> green -> dark red)."""
    x = np.clip(x, 0.0, 1.0)[..., None]
    powers = x ** np.arange(6)  # [..., 6]
    rgb = powers @ _TURBO.T
    return (np.clip(rgb, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


class RenderIntrinsics(BaseModel):
    model_config = ConfigDict(allow_inf_nan=False)
    fx: float = Field(..., description="focal length x in pixels (> 0)")
    fy: float = Field(..., description="focal length y in pixels (> 0)")
    cx: float = Field(..., description="principal point x in pixels (OpenCV: pixel centres at integers)")
    cy: float = Field(..., description="principal point y in pixels")


class RenderRequest(BaseModel):
    model_config = ConfigDict(allow_inf_nan=False)   # NaN / inf numbers are 422, like any other bad value
    pose: list[list[float]] | list[float] = Field(
        ..., description="4x4 camera-to-world, row-major (4 rows of 4, or 16 numbers), OpenCV axes "
        "(x right, y down, z forward); the rotation must be orthonormal with det +1"
    )
    intrinsics: RenderIntrinsics
    width: int = Field(..., ge=1, le=MAX_SIDE, description=f"image width in pixels (1..{MAX_SIDE})")
    height: int = Field(..., ge=1, le=MAX_SIDE, description=f"image height in pixels (1..{MAX_SIDE})")
    mode: Mode = Field("rgb", description="rgb | depth | heatmap | labels")
    text: str | None = Field(None, description="heatmap: the query text (needs a text encoder)")
    embedding: list[float] | None = Field(None, description="heatmap: a raw [D] query vector instead of text")
    classes: list[str] | None = Field(None, min_length=1, description="labels: class names (at most --max-classes)")
    embeddings: list[list[float]] | None = Field(
        None, min_length=1, description="labels: [C, D] class vectors instead of names (at most --max-embedding-rows)"
    )
    score_range: tuple[float, float] | None = Field(
        None, description="heatmap: scores mapped to the ends of the colour map (default: the 2nd..98th "
        "percentile of the covered pixels' scores; headers X-Score-Min / X-Score-Max / X-Score-Range)"
    )
    background: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="rgb: background colour in [0, 1]")
    min_alpha: float = Field(0.5, ge=0.0, le=1.0, description="pixels with less accumulated opacity are "
                             "'no depth' / uncovered / label 0")
    topk: int = Field(5, ge=1, le=16, description="heatmap / labels: Gaussians per pixel (supp. B.2 uses 5)")


def _invalid(field: str, message: str) -> ServiceError:
    return ServiceError("INVALID_ARGUMENT", 422, f"{field}: {message}", field)


def check_request(body: RenderRequest, settings: Settings) -> tuple[torch.Tensor, Intrinsics]:
    """The pose as float64 [4, 4] and the intrinsics; ServiceError (422, field named; 413 over the
    render memory budget) otherwise."""
    rows = body.pose
    flat = [v for r in rows for v in r] if rows and isinstance(rows[0], list) else list(rows)
    nested_ok = not (rows and isinstance(rows[0], list)) or (len(rows) == 4 and all(len(r) == 4 for r in rows))
    if len(flat) != 16 or not nested_ok:
        shape = [len(r) for r in rows] if rows and isinstance(rows[0], list) else len(rows)
        raise _invalid("pose", f"got {shape} numbers (row lengths), expected a 4x4 matrix (4 rows of 4, or 16 numbers)")
    try:
        pose = check_pose(torch.tensor(flat, dtype=torch.float64).reshape(4, 4), field="pose",
                          world_bound=settings.world_bound_m)
    except FrameError as exc:
        raise _invalid("pose", str(exc).removeprefix("pose: ")) from exc
    k = body.intrinsics
    try:   # the engine's checks: finite in float32, fx / fy > 0, sane ranges
        K = check_intrinsics(Intrinsics(k.fx, k.fy, k.cx, k.cy))
    except FrameError as exc:
        raise _invalid(exc.field, str(exc).removeprefix(f"{exc.field}: ")) from exc
    max_pixels = settings.max_render_pixels
    pixels = body.width * body.height
    if pixels > max_pixels:
        raise _invalid("width", f"width x height = {body.width} x {body.height} = {pixels} pixels, expected at "
                       f"most {max_pixels} (the server's --max-render-pixels)")
    if body.mode == "heatmap" and (body.text is None) == (body.embedding is None):
        raise _invalid("text", "mode 'heatmap' needs exactly one of 'text' or 'embedding', got "
                       + ("both" if body.text is not None else "neither"))
    if body.mode == "labels" and (body.classes is None) == (body.embeddings is None):
        raise _invalid("classes", "mode 'labels' needs exactly one of 'classes' or 'embeddings', got "
                       + ("both" if body.classes is not None else "neither"))
    if body.text is not None:
        check_text("text", body.text, settings)
    if body.classes is not None:
        check_texts("classes", body.classes, settings, "max_classes")
    if body.embeddings is not None:
        check_rows("embeddings", body.embeddings, settings)
    if body.mode in ("heatmap", "labels"):   # before any [H, W, k, C] buffer is built
        n = 1 if body.mode == "heatmap" else len(body.classes or body.embeddings)
        check_render_budget(body.width, body.height, n, body.topk, settings)
    if body.score_range is not None:
        lo, hi = body.score_range
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            raise _invalid("score_range", f"got {list(body.score_range)}, expected two finite numbers [lo, hi], lo < hi")
    bg = np.asarray(body.background)
    if not (np.isfinite(bg).all() and (bg >= 0).all() and (bg <= 1).all()):
        raise _invalid("background", f"got {list(body.background)}, expected 3 numbers in [0, 1]")
    return pose, K


HEATMAP_PERCENTILES = (2.0, 98.0)
"""Default heatmap range: these percentiles of the covered pixels' scores. Min..max let a few outlier
pixels set the ends of the colour map, so the bulk of a view (99% of the pixels of a 7-Scenes view
within a fifth of the range) came out one flat colour."""


def heatmap_range(scores: np.ndarray, requested: tuple[float, float] | None = None
                  ) -> tuple[tuple[float, float], str]:
    """((lo, hi), source) mapped to the ends of the heatmap colour map, for the covered pixels'
    ``scores`` [N] float32: the request's ``score_range`` when given ("request"), else the
    :data:`HEATMAP_PERCENTILES` of the scores ("percentiles-2-98"), widened to min..max when those
    coincide (a near-constant view, "min-max"); (0, 1) when no pixel is covered ("none")."""
    if requested is not None:
        return (float(requested[0]), float(requested[1])), "request"
    if scores.size == 0:
        return (0.0, 1.0), "none"
    lo, hi = (float(v) for v in np.percentile(scores, HEATMAP_PERCENTILES))
    if hi > lo:
        p0, p1 = HEATMAP_PERCENTILES
        return (lo, hi), f"percentiles-{p0:g}-{p1:g}"
    return (float(scores.min()), float(scores.max())), "min-max"


def _png(array: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def encode(body: RenderRequest, out, n_classes: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """(raw array, PNG array, extra headers) of a RenderOutput for the request's mode."""
    alpha = out.alpha.detach().cpu().numpy()
    covered = alpha >= body.min_alpha
    headers: dict[str, str] = {}
    if body.mode == "rgb":
        raw = out.rgb.detach().cpu().float().numpy()  # [H, W, 3] float32 in [0, 1]
        return raw, (np.clip(raw, 0, 1) * 255 + 0.5).astype(np.uint8), headers
    if body.mode == "depth":
        raw = np.where(covered, out.depth.detach().cpu().float().numpy(), 0.0).astype(np.float32)  # [H, W] m
        mm = np.clip(np.rint(raw * 1000.0), 0, 65535).astype(np.uint16)
        headers["X-Depth-Scale"] = "1000"
        return raw, mm, headers
    values = out.values.detach().cpu().float().numpy()  # [H, W, C]
    covered &= (out.topk_ids[..., 0] >= 0).cpu().numpy()
    if body.mode == "heatmap":
        raw = np.where(covered, values[..., 0], np.nan).astype(np.float32)  # [H, W], NaN = uncovered
        (lo, hi), source = heatmap_range(raw[covered], body.score_range)
        x = (np.nan_to_num(raw, nan=lo) - lo) / max(hi - lo, 1e-12)
        img = np.where(covered[..., None], turbo(x), 0).astype(np.uint8)
        headers |= {"X-Score-Min": f"{lo:.6g}", "X-Score-Max": f"{hi:.6g}", "X-Score-Range": source,
                    "X-Colormap": "turbo"}
        return raw, img, headers
    # labels: class i -> i + 1, 0 = none (uncovered, or no Gaussian with semantics among the top-k)
    dtype = np.uint8 if n_classes <= 254 else np.uint16
    lab = values.argmax(-1) + 1
    lab = np.where(covered & (values.sum(-1) > 0), lab, 0).astype(dtype)
    headers["X-Num-Classes"] = str(n_classes)
    return lab, lab, headers


def semantic_queries(body: RenderRequest, s: Session, embed) -> torch.Tensor:
    """[Q, D] unit query vectors of a heatmap (Q = 1) or labels (Q = C) request."""
    heat = body.mode == "heatmap"
    field = "embedding" if heat else "embeddings"
    texts = ([body.text] if body.text is not None else None) if heat else body.classes
    try:
        emb = embed(texts, body.embedding if heat else body.embeddings, s)
    except ServiceError as exc:
        if exc.field == "embedding":
            exc.field, exc.message = field, exc.message.replace("embedding", field, 1)
        raise
    emb = emb.reshape(1, -1) if heat else emb  # [1, D] or [C, D]
    dim = getattr(s.mapper, "feature_dim", None)
    if texts is None and dim is not None and emb.shape[-1] != dim:
        raise _invalid(field, f"got vectors of {emb.shape[-1]} numbers, expected {dim} (the map's feature "
                       "dimension)")
    return emb


def add_render_route(app: FastAPI, manager, session_of, embed, Key, metrics=None) -> None:
    """Install ``POST /v1/sessions/{sid}/render`` on the REST app (called by ``create_app``)."""
    settings = manager.settings
    slots = threading.BoundedSemaphore(settings.render_threads)

    @app.post(
        "/v1/sessions/{sid}/render", tags=["render"], response_class=Response,
        responses=answers(None, 400, 401, 404, 409, 413, 422, 429, 503, content={PNG: BINARY, NPY: BINARY, MSGPACK: BINARY},
                          description="PNG (rgb 8-bit, depth 16-bit mm, heatmap Turbo 8-bit, labels class index + 1), "
                          "or the raw array with Accept: application/x-npy / application/vnd.msgpack"),
    )
    def render_view_endpoint(sid: str, body: RenderRequest, key: Key,
                             accept: Annotated[str | None, Header()] = None) -> Response:
        from embodiedsplat.render import render

        t0 = time.perf_counter()
        s: Session = session_of(sid, key)
        pose, K = check_request(body, settings)
        if not hasattr(s.mapper, "gaussians"):
            raise ServiceError("FAILED_PRECONDITION", 409, "this server keeps no map (--mapper noop)", "mode")
        emb = None
        if body.mode in ("heatmap", "labels"):
            emb = semantic_queries(body, s, embed)
        with s.lock:  # a consistent copy of the map between two frames; the writer waits only for this
            g = s.mapper.gaussians()
            dev = g.means.device
            arrays = [t.detach().clone() for t in (g.means, g.quats, g.scales, g.opacities, g.colors)]
            values = None
            if body.mode == "heatmap":
                values = s.mapper.query(emb.to(dev)).reshape(-1).float().clone()       # [M]
            elif body.mode == "labels":
                values = s.mapper.classify(emb.to(dev), return_probs=True).float().clone()  # [M, C]
        with slots:
            out = render(*arrays, pose, K, body.width, body.height, background=body.background,
                         gaussian_values=values, topk=body.topk)
        raw, img, headers = encode(body, out, 0 if emb is None else int(emb.shape[0]))
        ms = (time.perf_counter() - t0) * 1e3
        if metrics is not None:
            metrics.query.labels("render").observe(ms)
        headers |= {"X-Render-Ms": f"{ms:.1f}", "X-Num-Gaussians": str(int(arrays[0].shape[0])),
                    "X-Render-Mode": body.mode}
        if accept and NPY in accept:
            buf = io.BytesIO()
            np.save(buf, raw, allow_pickle=False)
            return Response(buf.getvalue(), media_type=NPY, headers=headers)
        if accept and MSGPACK in accept:
            le = raw.astype(raw.dtype.newbyteorder("<"), copy=False)
            packed = msgpack.packb({
                "mode": body.mode, "dtype": le.dtype.str, "shape": list(le.shape), "data": le.tobytes(),
                **{k.removeprefix("X-").lower().replace("-", "_"): v for k, v in headers.items()},
            })
            return Response(packed, media_type=MSGPACK, headers=headers)
        return Response(_png(img), media_type=PNG, headers=headers)
