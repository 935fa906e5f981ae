"""Per-API-key quotas: a request rate (one token bucket per key, REST requests and gRPC calls alike)
and the error of the sessions-per-key quota (checked in ``SessionManager.create``).

Only presented, accepted keys are metered: with auth off there is no tenant to tell apart (the
service's global limits, e.g. ``max_sessions``, still apply).
"""

from __future__ import annotations

import math
import threading
import time

from .validation import LimitExceeded


class QuotaExceeded(LimitExceeded):
    """A per-key quota is used up: HTTP 429, gRPC RESOURCE_EXHAUSTED; ``limit`` names the setting."""

    def __init__(self, field: str, message: str, limit: str, value):
        super().__init__(field, message, limit, value, http=429)
        self.code = "RESOURCE_EXHAUSTED"


class RateLimited(QuotaExceeded):
    """Over ``key_requests_per_s``: 429 with ``Retry-After`` (the seconds until a token is back)."""

    def __init__(self, rate: float, retry_after_s: float):
        super().__init__("authorization", "too many requests for this API key", "key_requests_per_s", rate)
        self.retry_after_s = retry_after_s

    @property
    def retry_after(self) -> str:
        """``Retry-After`` in whole seconds, at least 1 (RFC 9110 allows no fractions)."""
        return str(max(1, math.ceil(self.retry_after_s)))


class KeyRateLimiter:
    """Token buckets of ``burst`` tokens refilled at ``rate`` per second, one per key (``rate`` 0 = off).

    The table holds one small entry per accepted key; keys are the configured ones, so it is bounded."""

    def __init__(self, rate: float, burst: int, clock=time.monotonic):
        self.rate, self.burst, self.clock = float(rate), max(1, int(burst)), clock
        self._buckets: dict[str, tuple[float, float]] = {}   # key -> (tokens, time of the last update)
        self._lock = threading.Lock()

    def admit(self, key: str | None) -> None:
        """Take one token of ``key``'s bucket; raises :class:`RateLimited` when it is empty."""
        if key is None or self.rate <= 0:
            return
        with self._lock:
            now = self.clock()
            tokens, then = self._buckets.get(key, (float(self.burst), now))
            tokens = min(float(self.burst), tokens + (now - then) * self.rate)
            if tokens < 1.0:
                self._buckets[key] = (tokens, now)
                raise RateLimited(self.rate, (1.0 - tokens) / self.rate)
            self._buckets[key] = (tokens - 1.0, now)
