"""Checksummed, atomically written snapshots of ``mapper.state_dict()`` (plus caller metadata).

File layout::

    b"EMBODIEDSPLAT-SNAPSHOT 1\\n"
    one JSON line: {"sha256": <hex of payload>, "size": <payload bytes>, "meta": {...}}
    payload: torch.save(state_dict)   (loaded with weights_only=True: tensors and plain containers only)

Writes go to a temporary file in the same directory, are fsync'ed, then renamed over the target,
so a crash leaves either the old snapshot or the new one, never a torn file.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch

from ..errors import StateError

MAGIC = b"EMBODIEDSPLAT-SNAPSHOT 1\n"


def save_snapshot(path: str | os.PathLike, state: dict, meta: dict | None = None,
                  before_rename: Callable[[Path], object] | None = None) -> Path:
    """Atomically write ``state`` (a state dict of tensors / plain values) with JSON-able ``meta``.

    ``before_rename(temp_path)`` is called once the temporary file is written and fsynced, just before
    it replaces ``path`` (a test hook: a crash there leaves the old snapshot and a stale temp file).
    """
    path = Path(path)
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    head = json.dumps({"sha256": hashlib.sha256(payload).hexdigest(), "size": len(payload), "meta": meta or {}})
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(MAGIC)
            f.write(head.encode("utf-8") + b"\n")
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        if before_rename is not None:
            before_rename(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:  # persist the rename itself
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass
    return path


def read_snapshot_meta(path: str | os.PathLike) -> dict:
    """The header of a snapshot (``sha256``, ``size``, ``meta``) without loading the payload."""
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise StateError(f"{path}: not an EmbodiedSplat snapshot (bad magic)")
        return json.loads(f.readline())


def load_snapshot(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> tuple[dict, dict]:
    """Read and verify a snapshot; returns ``(state_dict, meta)``. Raises StateError when corrupt."""
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise StateError(f"{path}: not an EmbodiedSplat snapshot (bad magic)")
        try:
            head = json.loads(f.readline())
        except ValueError as exc:
            raise StateError(f"{path}: corrupt snapshot header ({exc})") from None
        payload = f.read()
    if len(payload) != head.get("size") or hashlib.sha256(payload).hexdigest() != head.get("sha256"):
        raise StateError(f"{path}: checksum mismatch (size {len(payload)}, expected {head.get('size')})")
    state = torch.load(io.BytesIO(payload), map_location=map_location, weights_only=True)
    return state, head.get("meta", {})


__all__ = ["MAGIC", "load_snapshot", "read_snapshot_meta", "save_snapshot"]
