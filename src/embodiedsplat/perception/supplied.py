"""The "supplied" backend: perception computed by the caller's own models arrives with the frame."""

from __future__ import annotations

import time

import torch

from ..errors import ConfigError, EmbeddingSpaceError, FrameError
from ..frame import Frame
from .base import Perception

__all__ = ["SuppliedPerception"]


class SuppliedPerception(Perception):
    """Validates and passes through caller-supplied ``instance_ids`` + ``instance_features``.

    Args:
        dim: D of the caller's features.
        space: the caller's embedding-space name. Frames naming another space are rejected; a
            frame without a space name is taken to be in this space.
        require_all_used: also reject feature rows that no pixel refers to.

    :meth:`encode_text` raises :class:`~embodiedsplat.perception.TextEncodingUnavailable`: embed
    queries with the same model that made the features and query the map by embedding.
    """

    def __init__(self, dim: int, space: str = "supplied", require_all_used: bool = False):
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ConfigError("dim", f"got {dim!r}, expected the positive feature dimension D of the supplied features")
        if not isinstance(space, str) or not space:
            raise ConfigError("space", f"got {space!r}, expected a non-empty embedding-space name")
        super().__init__(None, None, None, space=space, dim=dim)
        self.require_all_used = bool(require_all_used)

    def process(self, frame: Frame) -> Frame:
        """Validate the frame's own perception; returns it (with the space name filled in)."""
        t0 = time.perf_counter()
        if not isinstance(frame, Frame):
            raise FrameError("frame", f"got {type(frame).__name__}, expected embodiedsplat.Frame")
        if not frame.has_perception:
            raise FrameError(
                "instance_ids",
                "missing: the 'supplied' perception backend needs frames carrying instance_ids and "
                "instance_features",
            )
        space = frame.embedding_space
        if space is not None and space != self.space:
            raise EmbeddingSpaceError(
                f"embedding_space: got {space!r}, expected {self.space!r} (the configured supplied space)"
            )
        feats = frame.instance_features  # [M, D]; shape, dtype, finiteness, norms checked by Frame
        if feats.shape[1] != self.dim:
            raise EmbeddingSpaceError(
                f"instance_features: got dimension {feats.shape[1]}, expected D={self.dim} of space {self.space!r}"
            )
        ids = frame.instance_ids  # [H, W] int64, values in [-1, M-1] checked by Frame
        if self.require_all_used and feats.shape[0]:
            used = torch.bincount(ids[ids >= 0], minlength=feats.shape[0]) > 0
            if not bool(used.all()):
                bad = int(torch.nonzero(~used)[0, 0])
                raise FrameError("instance_features", f"row {bad} is referenced by no pixel of instance_ids")
        out = frame if space is not None else frame.with_perception(ids, feats, self.space)
        dt = (time.perf_counter() - t0) * 1e3
        self.last_timings = {"segment": 0.0, "features": 0.0, "validate": dt, "total": dt}
        return out
