"""The perception seam: protocols of the three stages and the :class:`Perception` bundle."""

from __future__ import annotations

import copy
import time
from typing import Protocol, runtime_checkable

import torch

from ..errors import EmbodiedSplatError, FrameError
from ..frame import Frame

__all__ = [
    "Segmenter",
    "ImageFeatureExtractor",
    "TextEncoder",
    "Perception",
    "TextEncodingUnavailable",
    "check_texts",
    "num_instances",
]


class TextEncodingUnavailable(EmbodiedSplatError, NotImplementedError):
    """This perception bundle has no text encoder (e.g. the "supplied" backend): query by embedding."""


@runtime_checkable
class Segmenter(Protocol):
    """Frame -> class-agnostic instance ids."""

    def segment(self, frame: Frame) -> torch.Tensor:
        """[H, W] int64 instance ids 0..M-1, -1 = no instance (CPU)."""
        ...


@runtime_checkable
class ImageFeatureExtractor(Protocol):
    """Frame + instance ids -> one unit feature per instance."""

    dim: int

    def extract(self, frame: Frame, instance_ids: torch.Tensor) -> torch.Tensor:
        """``instance_ids`` [H, W] int64 (ids 0..M-1, -1 none) -> [M, D] float32 unit rows (CPU)."""
        ...


@runtime_checkable
class TextEncoder(Protocol):
    """Texts -> unit vectors in the same space as the image features."""

    dim: int

    def encode(self, texts: list[str]) -> torch.Tensor:
        """[Q, D] float32 unit rows (CPU)."""
        ...


def check_texts(texts) -> list[str]:
    """Validate a query list (a single string is accepted and wrapped)."""
    if isinstance(texts, str):
        texts = [texts]
    if not isinstance(texts, (list, tuple)) or not all(isinstance(t, str) for t in texts):
        raise FrameError("texts", f"got {type(texts).__name__}, expected a list of strings")
    return list(texts)


def num_instances(instance_ids: torch.Tensor) -> int:
    """M = max id + 1 (0 when every pixel is -1)."""
    return int(instance_ids.max()) + 1 if instance_ids.numel() else 0


class Perception:
    """A segmenter, an image-feature extractor and a text encoder sharing one embedding space.

    Args:
        segmenter: a :class:`Segmenter`.
        extractor: an :class:`ImageFeatureExtractor` of dimension ``dim``.
        text_encoder: a :class:`TextEncoder` of the same dimension, or None (queries by embedding).
        space: name of the embedding space (e.g. ``"conse-effnetlite0-minilm"``); the mapper
            records it and rejects frames and queries of another space.

    Attributes:
        last_timings: milliseconds per stage of the last :meth:`process` call
            (``"segment"``, ``"features"``, ``"total"``).
        threads: torch intra-op thread count :meth:`process` runs with (None: leave torch's as it is).
            numba's parallel kernels (the map's semantic kernels) set their calling thread's OpenMP
            count to all cores, and the CPU build of torch shares that count, so a mapping loop that
            set ``torch.set_num_threads(1)`` would run perception on every core from its first fusion
            on; with ``threads`` set, :meth:`process` sets the count back when it was moved.
    """

    def __init__(
        self,
        segmenter: Segmenter | None,
        extractor: ImageFeatureExtractor | None,
        text_encoder: TextEncoder | None,
        space: str,
        dim: int | None = None,
    ):
        if not isinstance(space, str) or not space:
            raise FrameError("space", f"got {space!r}, expected a non-empty embedding-space name")
        if dim is None:
            dim = extractor.dim if extractor is not None else getattr(text_encoder, "dim", None)
        if not isinstance(dim, int) or dim < 1:
            raise FrameError("dim", f"got {dim!r}, expected a positive int")
        for name, part in (("extractor", extractor), ("text_encoder", text_encoder)):
            if part is not None and part.dim != dim:
                raise FrameError(name, f"has dim {part.dim}, expected {dim} (one embedding space)")
        self.segmenter = segmenter
        self.extractor = extractor
        self.text_encoder = text_encoder
        self.space = space
        self.dim = dim
        self.last_timings: dict[str, float] = {}
        self.threads: int | None = None

    def process(self, frame: Frame) -> Frame:
        """Segment ``frame`` and describe each instance.

        Returns:
            ``frame.with_perception(instance_ids [H, W] int64, features [M_t, D] float32 unit, space)``.
            Perception already on the frame is replaced. An extractor with ``fill_depth`` (the
            ``conse`` worktop hole fill, off by default) may also give depth to some holes: the
            returned frame then has that depth and a ``depth_confidence`` below 1 on those pixels.
        """
        if not isinstance(frame, Frame):
            raise FrameError("frame", f"got {type(frame).__name__}, expected embodiedsplat.Frame")
        if self.threads is not None and torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        t0 = time.perf_counter()
        ids = self.segmenter.segment(frame)
        sensed = frame  # the segmenter, the split and the features see the sensed depth only
        fill = getattr(self.extractor, "fill_depth", None)  # optional: depth for holes, by a prior
        if fill is not None:
            frame, ids = fill(frame, ids)
        split = getattr(self.extractor, "split_segments", None)  # optional: carve segments by a prior
        if split is not None:
            ids = split(sensed, ids)
        t1 = time.perf_counter()
        feats = self.extractor.extract(sensed, ids)
        t2 = time.perf_counter()
        self.last_timings = {
            "segment": (t1 - t0) * 1e3,
            "features": (t2 - t1) * 1e3,
            "total": (t2 - t0) * 1e3,
        }
        return frame.with_perception(ids, feats, self.space)

    def set_gravity(self, gravity) -> None:
        """Direction of gravity in world coordinates (3 numbers, e.g. an IMU's; None: estimate it) for
        the parts that use it (the structure prior of the ``conse`` backend); a no-op for the others."""
        for part in (self.segmenter, self.extractor):
            if hasattr(part, "set_gravity"):
                part.set_gravity(gravity)

    def for_map(self, gravity=None) -> Perception:
        """The bundle one map uses: ``self`` when no part keeps per-map state, else a shallow copy that
        shares the models and owns fresh per-map state (the structure prior's floor-height and gravity
        estimates, which must not mix the world frames of two maps, e.g. two sessions of one server).
        ``gravity`` (world coordinates) is set on that copy only."""
        parts = {name: getattr(self, name) for name in ("segmenter", "extractor")}
        if not any(hasattr(p, "for_map") for p in parts.values()):
            return self
        bundle = copy.copy(self)
        for name, part in parts.items():
            if hasattr(part, "for_map"):
                setattr(bundle, name, part.for_map())
        bundle.last_timings = {}
        if gravity is not None:
            bundle.set_gravity(gravity)
        return bundle

    def encode_text(self, texts: list[str]) -> torch.Tensor:
        """[Q, D] float32 unit vectors (CPU) in :attr:`space`."""
        if self.text_encoder is None:
            raise TextEncodingUnavailable(
                f"perception space {self.space!r} has no text encoder; query the map by embedding"
            )
        texts = check_texts(texts)
        if not texts:
            return torch.zeros(0, self.dim)
        return self.text_encoder.encode(texts)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(space={self.space!r}, dim={self.dim}, "
            f"segmenter={type(self.segmenter).__name__}, extractor={type(self.extractor).__name__})"
        )
