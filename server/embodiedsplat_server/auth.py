"""API keys: checked in constant time (REST and gRPC). ``--api-keys-file`` is merged into
``Settings.api_keys`` when the settings are built, so every "is auth on" test sees the same keys."""

from __future__ import annotations

import hashlib
import hmac
from pathlib import Path

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .settings import Settings


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8", "surrogatepass")).digest()


def read_key_file(path: str | Path) -> list[str]:
    """One key per line; blank lines and ``#`` comments are skipped (a mounted secret works as is)."""
    keys = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            keys.append(line)
    if not keys:
        raise ValueError(f"{path}: no API keys in the file")
    return keys


class ApiKeys:
    """The accepted keys, kept as SHA-256 digests. :meth:`check` compares the presented key's digest with
    every accepted digest by :func:`hmac.compare_digest` (no early exit), so neither the time of a
    string comparison nor of a set lookup tells a caller how close a guess was."""

    def __init__(self, keys: list[str]):
        self._digests = [_digest(k) for k in dict.fromkeys(keys)]

    @classmethod
    def from_settings(cls, settings: Settings) -> ApiKeys:
        return cls(settings.api_keys)

    @property
    def enabled(self) -> bool:
        return bool(self._digests)

    def check(self, key: str | None) -> bool:
        if key is None:
            return False
        presented = _digest(key)
        ok = False
        for d in self._digests:
            ok |= hmac.compare_digest(presented, d)
        return ok
