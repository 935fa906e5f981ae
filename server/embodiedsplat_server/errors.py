"""The service's errors (no protobuf, no web framework: the front ends map them)."""

from __future__ import annotations

from embodiedsplat.errors import FrameError


class ServiceError(Exception):
    """An error with a gRPC code name and an HTTP status (mapped by the two front ends)."""

    def __init__(self, code: str, http: int, message: str, field: str = ""):
        super().__init__(message)
        self.code, self.http, self.message, self.field = code, http, message, field


class FrameTooLarge(FrameError):
    """A decoded image exceeds the configured pixel budget (RESOURCE_EXHAUSTED)."""
