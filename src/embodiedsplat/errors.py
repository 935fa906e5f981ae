"""Typed errors raised at the engine's public boundaries.

Every message names the offending field, the value seen and what was expected, so that a
caller (or the service, which maps these onto gRPC / HTTP status codes) can act on it.
"""

from __future__ import annotations


class EmbodiedSplatError(Exception):
    """Base class of all errors the engine raises on purpose."""


class FieldError(EmbodiedSplatError, ValueError):
    """An input field is wrong; ``str(error)`` is ``"<field>: <what was seen and expected>"``.

    Attributes:
        field: name of the offending field or argument, e.g. ``"pose"`` or ``"quats"``.
    """

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


class FrameError(FieldError):
    """A frame (or its perception output) is malformed; the map was not changed."""


class ConfigError(FieldError):
    """A configuration value is out of its allowed range."""


class SparseFieldError(FieldError):
    """Inputs of a sparse-field kernel are malformed (shape, dtype, device or codebook id range)."""


class RenderError(FieldError):
    """A render input (Gaussian array, camera or option) is malformed."""


class SearchError(FieldError):
    """A search input (scores, query embeddings, ``k``, box options) is malformed."""


class EmbeddingSpaceError(EmbodiedSplatError, ValueError):
    """Features or queries come from another embedding space (or dimension) than the map's codebook."""


class StateError(EmbodiedSplatError, ValueError):
    """A state dict cannot be loaded (wrong version, missing keys, inconsistent shapes)."""


class CheckpointError(FieldError):
    """A network checkpoint (the full variant's weights) is missing, unreadable or does not fit."""
