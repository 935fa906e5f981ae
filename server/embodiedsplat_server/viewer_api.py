"""The browser viewer: the page at ``/viewer`` and the two compact routes it reads the map through.

- ``GET /v1/sessions/{id}/splat``: the map as ``.splat`` records (32 bytes each, see
  :mod:`embodiedsplat.io.splat`, most important first), sent from memory. ``X-Map-Revision`` names
  the exact map it was built from (the mapper's revision + a CRC-32 of the records).
- ``POST /v1/sessions/{id}/scores`` (``{"text": ...}`` or ``{"embedding": [D]}``): one uint8 per
  Gaussian, in the order of the ``.splat`` records of the same map, ``round(255 * (s - lo) / (hi - lo))``
  with ``lo`` / ``hi`` = min / max of the scores in ``X-Score-Min`` / ``X-Score-Max``, and the
  ``X-Map-Revision`` of the map scored: the page applies the scores only to the splats of that revision.
  ``?order=store``: in the map's own order instead (that of ``.../splat/updates``).
- ``GET /v1/sessions/{id}/splat/updates?since=REV``: what the live page reads. 16-byte records in Spark's
  packed layout (:mod:`embodiedsplat.io.packed_splat`: centres as float16 offsets from ``X-Origin``) in
  the map's own (store) order, so a Gaussian keeps its position between revisions; with ``since`` = a
  revision this server sent recently (and the same origin), only the records that are new or changed
  since (``X-Update: delta``: ``uint32 n``, ``n`` uint32 record indices ascending, ``n`` records; the map
  now holds ``X-Num-Gaussians`` records, the page drops those past it), else the whole map (``X-Update:
  full``).
- ``POST /v1/sessions/{id}/classes_of``: the top classes (probabilities) of a few Gaussians (store-order
  indices) over a class list: what a click on a splat shows.
- ``GET /v1/sessions/{id}/keyframes``: the keyframe cameras (pose, intrinsics, image size), the last
  one being the stream's current keyframe, and ``current``: the pose of the last frame applied (a
  keyframe or not).

The page itself is a static bundle built from ``web/viewer/`` (npm + esbuild) and shipped in
``viewer_static/``; ``build-info.json`` there records a hash of the sources it was built from
(checked by ``web/viewer/check_bundle.py`` and the tests).
"""

# No ``from __future__ import annotations``: FastAPI reads these annotations at runtime.

import threading
import weakref
import zlib
from collections import OrderedDict
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
from fastapi import Depends, FastAPI, Header, Query
from fastapi.responses import RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field, model_validator

from embodiedsplat.errors import EmbeddingSpaceError
from embodiedsplat.io.packed_splat import gaussians_to_packed
from embodiedsplat.io.ply import view_arrays
from embodiedsplat.io.splat import gaussians_to_splat_records, splat_order

from .embeddings import query_embeddings
from .openapi_doc import BINARY, answers
from .sessions import ServiceError, Session
from .validation import LimitExceeded

STATIC_DIR = Path(__file__).with_name("viewer_static")
OCTETS = "application/octet-stream"
MAX_TEXT = 1000  # characters of one query text
MAX_KEYFRAMES = 1000  # cameras listed by .../keyframes (the most recent ones)
KEPT_REVISIONS = 2  # store-order maps kept per session to answer ``since`` (16 bytes per Gaussian each)
RECORD = 16  # bytes of a packed record (4 uint32)
DELTA_MAX_FRACTION = 0.5  # a delta bigger than this share of the full map is sent as the full map
MAX_CLASSES_OF = 256  # classes of one classes_of request
MAX_INDICES_OF = 32  # Gaussians of one classes_of request
MAX_PROB_ENTRIES = 1 << 26  # Gaussians x classes of the [M, C] probabilities classes_of computes (256 MB float32)


class ScoresRequest(BaseModel):
    text: str | None = Field(None, max_length=MAX_TEXT, description="the query text (needs a text encoder)")
    embedding: list[float] | None = Field(None, min_length=1, max_length=8192, description="a raw [D] query vector")

    @model_validator(mode="after")
    def one_source(self):
        if (self.text is None) == (self.embedding is None):
            raise ValueError("give exactly one of text, embedding")
        return self


class ClassesOfRequest(BaseModel):
    classes: list[Annotated[str, Field(max_length=MAX_TEXT)]] | None = Field(
        None, min_length=1, max_length=MAX_CLASSES_OF, description="class names (needs a text encoder)")
    embeddings: list[list[float]] | None = Field(None, min_length=1, max_length=MAX_CLASSES_OF,
                                                 description="[C, D] class vectors instead of names")
    indices: list[Annotated[int, Field(ge=0)]] = Field(..., min_length=1, max_length=MAX_INDICES_OF,
                                                       description="Gaussians, by index in the map's own order")
    top_k: int = Field(5, ge=1, le=64, description="classes listed per Gaussian")

    @model_validator(mode="after")
    def one_source(self):
        if (self.classes is None) == (self.embeddings is None):
            raise ValueError("give exactly one of classes, embeddings")
        return self


def map_revision(session: Session, records: np.ndarray) -> str:
    """``<map revision>-<crc32 of the records>`` (read under the session lock): equal revisions mean byte-equal
    ``.splat`` maps (the CRC also tells apart two maps of one revision number, e.g. a session made anew)."""
    rev = getattr(session.mapper, "revision", session.counters.frames_processed)
    return f"{int(rev)}-{zlib.crc32(np.ascontiguousarray(records).reshape(-1).view(np.uint8)):08x}"


def quantise_scores(scores: np.ndarray) -> tuple[np.ndarray, float, float]:
    """[M] float scores -> ([M] uint8, lo, hi): 0 = lo, 255 = hi (all 0 when the scores are all equal)."""
    s = np.nan_to_num(scores.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    if s.size == 0:
        return np.zeros(0, np.uint8), 0.0, 0.0
    lo, hi = float(s.min()), float(s.max())
    if hi <= lo:
        return np.zeros(s.shape, np.uint8), lo, hi
    return np.clip(np.rint(255.0 * (s - lo) / (hi - lo)), 0, 255).astype(np.uint8), lo, hi


def store_order_packed(view) -> tuple[np.ndarray, np.ndarray]:
    """([M, 4] ``<u4`` packed records in the map's own order (record i = Gaussian i), [3] origin)."""
    return gaussians_to_packed(view)


def changed_records(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """[K] uint32 ascending indices of ``new`` records that differ from ``old`` byte for byte, or are past
    its end (``old`` / ``new``: [M0, 4] / [M, 4] ``<u4`` packed records)."""
    n = min(len(old), len(new))
    a = np.ascontiguousarray(old[:n]).view(np.uint64).reshape(n, 2)
    b = np.ascontiguousarray(new[:n]).view(np.uint64).reshape(n, 2)
    diff = np.nonzero((a != b).any(axis=1))[0]
    return np.concatenate([diff, np.arange(n, len(new))]).astype(np.uint32)


def delta_body(new: np.ndarray, idx: np.ndarray) -> bytes:
    """``uint32 len(idx)``, the indices (uint32 LE), their records."""
    return (np.array([len(idx)], "<u4").tobytes() + idx.astype("<u4").tobytes() + new[idx].tobytes())


def origin_header(origin: np.ndarray) -> str:
    """``x,y,z`` (shortest exact decimal of each float)."""
    return ",".join(repr(float(v)) for v in origin)


class RecentMaps:
    """The last few store-order maps sent per session, by revision (sessions are weak keys: a deleted
    session's maps go with it)."""

    def __init__(self, keep: int = KEPT_REVISIONS):
        self.keep = keep
        self.lock = threading.Lock()
        self.by_session: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

    def get(self, session, revision: str | None) -> tuple[np.ndarray, np.ndarray] | None:
        with self.lock:
            maps = self.by_session.get(session)
            return None if maps is None or revision is None else maps.get(revision)

    def put(self, session, revision: str, records: np.ndarray, origin: np.ndarray) -> None:
        with self.lock:
            maps = self.by_session.setdefault(session, OrderedDict())
            maps[revision] = (records, origin)
            maps.move_to_end(revision)
            while len(maps) > self.keep:
                maps.popitem(last=False)


def add_viewer(app: FastAPI, manager) -> None:
    """Install the viewer's routes and the static page on the REST app (called by ``Service.start``)."""
    settings = manager.settings

    async def api_key(authorization: Annotated[str | None, Header()] = None) -> str | None:
        if not settings.api_keys:  # the same rule as every other route (rest.create_app)
            return None
        key = authorization[7:] if authorization and authorization.startswith("Bearer ") else None
        if key not in settings.api_keys:
            raise ServiceError("UNAUTHENTICATED", 401, "missing or invalid API key (Authorization: Bearer <key>)")
        return key

    Key = Annotated[str | None, Depends(api_key)]

    def map_session(sid: str, key: str | None) -> Session:
        s = manager.get(sid, key)
        if not hasattr(s.mapper, "gaussians"):
            raise ServiceError("FAILED_PRECONDITION", 409, "this server keeps no map (--mapper noop)")
        return s

    @app.get("/v1/sessions/{sid}/splat", tags=["viewer"], response_class=Response,
             responses=answers(None, 401, 404, 409, 422, 429, 503, content={OCTETS: BINARY},
                               description=".splat records, 32 bytes per Gaussian"))
    def splat(sid: str, key: Key) -> Response:
        s = map_session(sid, key)
        with s.lock:  # records are copies: the map may change once the lock is released
            records = gaussians_to_splat_records(s.mapper.gaussians())
            revision = map_revision(s, records)
        return Response(records.tobytes(), media_type=OCTETS,
                        headers={"X-Map-Revision": revision, "X-Num-Gaussians": str(len(records)),
                                 "Cache-Control": "no-store"})

    recent = RecentMaps()

    @app.get("/v1/sessions/{sid}/splat/updates", tags=["viewer"], response_class=Response,
             responses=answers(None, 401, 404, 409, 422, 429, 503, content={OCTETS: BINARY},
                               description="the map's packed records in store order, or those changed since REV"))
    def splat_updates(sid: str, key: Key,
                      since: Annotated[str | None, Query(max_length=64, description="the page's revision")] = None
                      ) -> Response:
        s = map_session(sid, key)
        with s.lock:
            records, origin = store_order_packed(s.mapper.gaussians())
            revision = map_revision(s, records)
        old = recent.get(s, since)
        recent.put(s, revision, records, origin)
        headers = {"X-Map-Revision": revision, "X-Num-Gaussians": str(len(records)), "X-Origin": origin_header(origin),
                   "Cache-Control": "no-store"}
        if old is not None and np.array_equal(old[1], origin):  # offsets from another origin: all records differ
            idx = changed_records(old[0], records)
            if len(idx) * (RECORD + 4) <= DELTA_MAX_FRACTION * RECORD * len(records):
                return Response(delta_body(records, idx), media_type=OCTETS,
                                headers=headers | {"X-Update": "delta", "X-Base-Revision": since})
        return Response(records.tobytes(), media_type=OCTETS, headers=headers | {"X-Update": "full"})

    @app.get("/v1/sessions/{sid}/keyframes", tags=["viewer"],
             responses=answers(None, 401, 404, 409, 422, 429, 503))
    def keyframes(sid: str, key: Key) -> dict:
        s = map_session(sid, key)
        with s.lock:
            views = list(getattr(s.mapper, "views", []))
            total = len(views)
            cams = [camera_of(v) for v in views[-MAX_KEYFRAMES:]]
            pose = getattr(s, "current_pose", None)
        # the stream's current camera: the last applied frame's pose (a keyframe or not), with the
        # intrinsics of the last keyframe (a skipped frame is never decoded)
        current = cams[-1] | {"pose": pose_rows(pose)} if cams and pose is not None else None
        return {"session_id": sid, "num_keyframes": total, "keyframes": cams, "current": current}

    @app.post("/v1/sessions/{sid}/scores", tags=["viewer"], response_class=Response,
              responses=answers(None, 400, 401, 404, 409, 413, 422, 429, 503, content={OCTETS: BINARY},
                                description="uint8 per Gaussian, .splat order (or store order)"))
    def scores(sid: str, body: ScoresRequest, key: Key,
               order: Annotated[str, Query(pattern="^(splat|store)$", description="splat (default) or store")] = "splat"
               ) -> Response:
        s = map_session(sid, key)
        emb = query_vector(body, s, manager)
        with s.lock:
            g = s.mapper.gaussians()
            values = s.mapper.query(emb.to(g.means.device)).reshape(-1).detach().cpu().double().numpy()  # [M]
            if order == "store":
                records, _ = store_order_packed(g)
                perm = np.arange(len(values))
            else:
                records = gaussians_to_splat_records(g)
                a = view_arrays(g)
                perm = splat_order(a["opacities"], a["scales"])  # the records' order
            revision = map_revision(s, records)
        q, lo, hi = quantise_scores(values[perm])
        return Response(q.tobytes(), media_type=OCTETS,
                        headers={"X-Map-Revision": revision, "X-Num-Gaussians": str(len(q)),
                                 "X-Score-Min": f"{lo:.6g}", "X-Score-Max": f"{hi:.6g}", "Cache-Control": "no-store"})

    @app.post("/v1/sessions/{sid}/classes_of", tags=["viewer"],
              responses=answers(None, 400, 401, 404, 409, 413, 422, 429, 503))
    def classes_of(sid: str, body: ClassesOfRequest, key: Key) -> dict:
        """The top classes of a few Gaussians: the probabilities ``segment`` takes its labels from, ranked."""
        s = map_session(sid, key)
        emb = query_embeddings(body.classes, body.embeddings, s, manager.perception, manager.text_cache)
        emb = emb.reshape(-1, emb.shape[-1])  # [C, D]
        names = body.classes or [str(i) for i in range(emb.shape[0])]
        dim = s.mapper.feature_dim
        if body.embeddings is not None and dim and emb.shape[-1] != dim:
            raise EmbeddingSpaceError(f"embeddings: got rows of {emb.shape[-1]} numbers, expected {dim} "
                                      "(the map's feature dimension)")
        with s.lock:
            m = len(s.mapper)
            bad = [i for i in body.indices if i >= m]
            if bad:
                raise ServiceError("INVALID_ARGUMENT", 422, f"indices: {bad[:5]} past the map's {m} Gaussians",
                                   "indices")
            if m * emb.shape[0] > MAX_PROB_ENTRIES:
                raise LimitExceeded("classes", f"{emb.shape[0]} classes x {m} Gaussians is over the "
                                    f"{MAX_PROB_ENTRIES} probabilities one request computes", "MAX_PROB_ENTRIES",
                                    MAX_PROB_ENTRIES, http=413)
            probs = s.mapper.classify(emb.to(s.mapper.gaussians().means.device), return_probs=True)  # [M, C]
            rows = probs[torch.as_tensor(body.indices)].detach().cpu().double()  # [N, C]
        k = min(body.top_k, rows.shape[1])
        top = torch.topk(rows, k, dim=1)
        out = []
        for i, vals, cls in zip(body.indices, top.values.tolist(), top.indices.tolist(), strict=True):
            semantic = bool(rows[len(out)].sum() > 0)  # no semantics: all probabilities 0
            out.append({"index": i, "semantic": semantic,
                        "top": [{"class": names[c], "class_index": c, "prob": v}
                                for v, c in zip(vals, cls, strict=True)] if semantic else []})
        return {"session_id": sid, "num_gaussians": m, "gaussians": out}

    @app.get("/viewer", include_in_schema=False)
    def viewer_root() -> RedirectResponse:
        return RedirectResponse("/viewer/", status_code=307)

    if (STATIC_DIR / "index.html").is_file():
        app.mount("/viewer/", StaticFiles(directory=STATIC_DIR, html=True), name="viewer")


def camera_of(view) -> dict:
    """A keyframe's camera as JSON: ``pose`` [4][4] camera-to-world (OpenCV axes), pinhole intrinsics and
    image size of its (strided) depth grid: the same field of view as the frame's."""
    h, w = view.depth.shape
    K = view.intrinsics
    return {"pose": pose_rows(view.pose),
            "fx": float(K.fx), "fy": float(K.fy), "cx": float(K.cx), "cy": float(K.cy), "width": int(w), "height": int(h)}


def pose_rows(pose) -> list[list[float]]:
    """A [4, 4] pose (tensor or array) as JSON rows (6 decimals, non-finite values as 0)."""
    p = pose.detach().cpu().double().numpy() if isinstance(pose, torch.Tensor) else np.asarray(pose, np.float64)
    p = np.nan_to_num(p.reshape(4, 4), nan=0.0, posinf=0.0, neginf=0.0)
    return [[round(float(v), 6) for v in row] for row in p]


def query_vector(body: ScoresRequest, s: Session, manager) -> torch.Tensor:
    """The unit [D] query vector of a scores request (the rules of ``POST /query``)."""
    texts = None if body.embedding is not None else [body.text]
    emb = query_embeddings(texts, body.embedding, s, manager.perception, manager.text_cache).reshape(-1)
    dim = s.mapper.feature_dim
    if body.embedding is not None and dim and emb.shape[-1] != dim:
        raise EmbeddingSpaceError(f"query embedding: got {emb.shape[-1]} numbers, expected {dim} "
                                  "(the map's feature dimension)")
    return emb


__all__ = ["STATIC_DIR", "RecentMaps", "ScoresRequest", "add_viewer", "camera_of", "changed_records", "delta_body",
           "ClassesOfRequest", "map_revision", "origin_header", "pose_rows", "quantise_scores", "query_vector",
           "store_order_packed"]
