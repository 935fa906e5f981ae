"""EmbodiedSplat streaming service: gRPC frame ingest and a REST API over per-session online maps."""

import os

# Before torch / numba load the OpenMP runtime (it reads this once): between parallel regions its
# threads sleep instead of spinning. A server's parallel kernels are short and far apart; spinning
# doubled the CPU of a lone query (13.5-15.4 -> 6.6-7.3 ms, same latency) and took cores from the
# decode and session threads. Set OMP_WAIT_POLICY yourself to override.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from .settings import Settings  # noqa: E402

__all__ = ["Settings"]
__version__ = "0.1.0"
