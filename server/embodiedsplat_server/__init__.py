"""EmbodiedSplat streaming service: gRPC frame ingest and a REST API over per-session online maps."""

from .settings import Settings

__all__ = ["Settings"]
__version__ = "0.1.0"
