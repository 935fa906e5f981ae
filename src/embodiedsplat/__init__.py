"""EmbodiedSplat: online open-vocabulary 3D Gaussian semantic mapping from posed RGB-D frames."""

from .config import MapConfig
from .errors import (
    ConfigError, EmbeddingSpaceError, EmbodiedSplatError, FrameError, SearchError, SparseFieldError, StateError,
)
from .frame import Frame, Intrinsics
from .mapper import FrameReport, GaussianView, OnlineMapper

__all__ = [
    "ConfigError", "EmbeddingSpaceError", "EmbodiedSplatError", "Frame", "FrameError", "FrameReport",
    "GaussianView", "Intrinsics", "MapConfig", "OnlineMapper", "SearchError", "SparseFieldError", "StateError",
]
__version__ = "0.1.0"
