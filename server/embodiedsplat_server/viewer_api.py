"""The browser viewer: the page at ``/viewer`` and the two compact routes it reads the map through.

- ``GET /v1/sessions/{id}/splat``: the map as ``.splat`` records (32 bytes each, see
  :mod:`embodiedsplat.io.splat`, most important first), sent from memory. ``X-Map-Revision`` names
  the exact map it was built from (the mapper's revision + a CRC-32 of the records).
- ``POST /v1/sessions/{id}/scores`` (``{"text": ...}`` or ``{"embedding": [D]}``): one uint8 per
  Gaussian, in the order of the ``.splat`` records of the same map, ``round(255 * (s - lo) / (hi - lo))``
  with ``lo`` / ``hi`` = min / max of the scores in ``X-Score-Min`` / ``X-Score-Max``, and the
  ``X-Map-Revision`` of the map scored: the page applies the scores only to the splats of that revision.

The page itself is a static bundle built from ``web/viewer/`` (npm + esbuild) and shipped in
``viewer_static/``; ``build-info.json`` there records a hash of the sources it was built from
(checked by ``web/viewer/check_bundle.py`` and the tests).
"""

# No ``from __future__ import annotations``: FastAPI reads these annotations at runtime.

import zlib
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
from fastapi import Depends, FastAPI, Header
from fastapi.responses import RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field, model_validator

from embodiedsplat.errors import EmbeddingSpaceError
from embodiedsplat.io.ply import view_arrays
from embodiedsplat.io.splat import gaussians_to_splat_records, splat_order

from .embeddings import query_embeddings
from .openapi_doc import BINARY, answers
from .sessions import ServiceError, Session

STATIC_DIR = Path(__file__).with_name("viewer_static")
OCTETS = "application/octet-stream"
MAX_TEXT = 1000  # characters of one query text


class ScoresRequest(BaseModel):
    text: str | None = Field(None, max_length=MAX_TEXT, description="the query text (needs a text encoder)")
    embedding: list[float] | None = Field(None, min_length=1, max_length=8192, description="a raw [D] query vector")

    @model_validator(mode="after")
    def one_source(self):
        if (self.text is None) == (self.embedding is None):
            raise ValueError("give exactly one of text, embedding")
        return self


def map_revision(session: Session, records: np.ndarray) -> str:
    """``<map revision>-<crc32 of the records>`` (read under the session lock): equal revisions mean byte-equal
    ``.splat`` maps (the CRC also tells apart two maps of one revision number, e.g. a session made anew)."""
    rev = getattr(session.mapper, "revision", session.counters.frames_processed)
    return f"{int(rev)}-{zlib.crc32(memoryview(records).cast('B')):08x}"


def quantise_scores(scores: np.ndarray) -> tuple[np.ndarray, float, float]:
    """[M] float scores -> ([M] uint8, lo, hi): 0 = lo, 255 = hi (all 0 when the scores are all equal)."""
    s = np.nan_to_num(scores.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    if s.size == 0:
        return np.zeros(0, np.uint8), 0.0, 0.0
    lo, hi = float(s.min()), float(s.max())
    if hi <= lo:
        return np.zeros(s.shape, np.uint8), lo, hi
    return np.clip(np.rint(255.0 * (s - lo) / (hi - lo)), 0, 255).astype(np.uint8), lo, hi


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

    @app.post("/v1/sessions/{sid}/scores", tags=["viewer"], response_class=Response,
              responses=answers(None, 400, 401, 404, 409, 413, 422, 429, 503, content={OCTETS: BINARY},
                                description="uint8 per Gaussian, .splat order"))
    def scores(sid: str, body: ScoresRequest, key: Key) -> Response:
        s = map_session(sid, key)
        emb = query_vector(body, s, manager)
        with s.lock:
            g = s.mapper.gaussians()
            records = gaussians_to_splat_records(g)
            revision = map_revision(s, records)
            a = view_arrays(g)
            order = splat_order(a["opacities"], a["scales"])  # the records' order
            values = s.mapper.query(emb.to(g.means.device)).reshape(-1).detach().cpu().double().numpy()  # [M]
        q, lo, hi = quantise_scores(values[order])
        return Response(q.tobytes(), media_type=OCTETS,
                        headers={"X-Map-Revision": revision, "X-Num-Gaussians": str(len(q)),
                                 "X-Score-Min": f"{lo:.6g}", "X-Score-Max": f"{hi:.6g}", "Cache-Control": "no-store"})

    @app.get("/viewer", include_in_schema=False)
    def viewer_root() -> RedirectResponse:
        return RedirectResponse("/viewer/", status_code=307)

    if (STATIC_DIR / "index.html").is_file():
        app.mount("/viewer/", StaticFiles(directory=STATIC_DIR, html=True), name="viewer")


def query_vector(body: ScoresRequest, s: Session, manager) -> torch.Tensor:
    """The unit [D] query vector of a scores request (the rules of ``POST /query``)."""
    texts = None if body.embedding is not None else [body.text]
    emb = query_embeddings(texts, body.embedding, s, manager.perception, manager.text_cache).reshape(-1)
    dim = s.mapper.feature_dim
    if body.embedding is not None and dim and emb.shape[-1] != dim:
        raise EmbeddingSpaceError(f"query embedding: got {emb.shape[-1]} numbers, expected {dim} "
                                  "(the map's feature dimension)")
    return emb


__all__ = ["STATIC_DIR", "ScoresRequest", "add_viewer", "map_revision", "quantise_scores", "query_vector"]
