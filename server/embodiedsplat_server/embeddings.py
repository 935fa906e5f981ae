"""Query embeddings of a request: raw vectors checked and normalised, or texts through the server's
text encoder (the same rules for query, segment, render and the viewer's scores)."""

from __future__ import annotations

import numpy as np
import torch

from .errors import ServiceError


def query_embeddings(texts: list[str] | None, vectors, session, perception, text_cache=None) -> torch.Tensor:
    """Unit float32 embeddings [Q, D] (or [D] for one raw vector) of ``vectors`` or else ``texts``.

    ``vectors``: a [D] or [Q, D] list of numbers (rows of one length, finite and non-zero in float32).
    ``texts`` need ``perception`` (a text encoder) in the space of ``session``'s map; ``text_cache`` (a
    :class:`~.text_cache.TextEmbeddingCache` of that encoder), when given, answers them.
    """
    if vectors is not None:  # numpy: a few small ops, ~10x less CPU than the same in torch
        lengths = {len(r) for r in vectors} if vectors and isinstance(vectors[0], list) else set()
        if len(lengths) > 1:
            raise ServiceError("INVALID_ARGUMENT", 422, f"embedding rows have different lengths "
                               f"({sorted(lengths)}), expected [Q, D]", "embedding")
        with np.errstate(over="ignore"):                      # beyond float32: inf, refused below
            v = np.asarray(vectors, dtype=np.float32)         # [D] or [Q, D]
        norm = np.sqrt(np.einsum("...d,...d->...", v, v, dtype=np.float64))[..., None]
        if not np.isfinite(norm).all() or (norm <= 1e-12).any():
            raise ServiceError("INVALID_ARGUMENT", 422, "embedding must be finite and non-zero", "embedding")
        return torch.from_numpy((v / norm).astype(np.float32))
    if perception is None:
        raise ServiceError("FAILED_PRECONDITION", 409,
                           "this server has no text encoder (--perception supplied): send embeddings", "text")
    space = getattr(perception, "space", None)
    if session.embedding_space and space and space != session.embedding_space:
        raise ServiceError("FAILED_PRECONDITION", 409,
                           f"the session's map is in space {session.embedding_space!r}; the server's text encoder "
                           f"is in {space!r}: send embeddings", "text")
    if text_cache is not None:
        return text_cache.encode(texts)
    return perception.encode_text(texts).float().cpu()
