"""Typed errors raised at the engine's public boundaries.

Every message names the offending field, the value seen and what was expected, so that a
caller (or the service, which maps these onto gRPC / HTTP status codes) can act on it.
"""

from __future__ import annotations


class EmbodiedSplatError(Exception):
    """Base class of all errors the engine raises on purpose."""


class FrameError(EmbodiedSplatError, ValueError):
    """A frame (or its perception output) is malformed; the map was not changed.

    Attributes:
        field: name of the offending field, e.g. ``"pose"`` or ``"instance_features"``.
    """

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


class ConfigError(EmbodiedSplatError, ValueError):
    """A configuration value is out of its allowed range."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


class EmbeddingSpaceError(EmbodiedSplatError, ValueError):
    """Features or queries come from another embedding space (or dimension) than the map's codebook."""


class StateError(EmbodiedSplatError, ValueError):
    """A state dict cannot be loaded (wrong version, missing keys, inconsistent shapes)."""


class SparseFieldError(EmbodiedSplatError, ValueError):
    """Inputs of a sparse-field kernel are malformed (shape, dtype, device or codebook id range).

    Attributes:
        field: the offending argument (``"idx"``, ``"w"``, ``"table"``, ``"out"`` or ``"backend"``).
    """

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


class RenderError(EmbodiedSplatError, ValueError):
    """A render input (Gaussian array, camera or option) is malformed.

    Attributes:
        field: name of the offending argument, e.g. ``"quats"`` or ``"width"``.
    """

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
