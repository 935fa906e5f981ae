"""Map exports of ``GET /v1/sessions/{id}/export``: PLY, ``.splat`` or zip, each built in a file of its own.

The map is copied into the export's arrays under the session lock (between two frames); the file is written
after the lock is released, to a unique name in the export folder, served, then removed. Concurrent exports
of one session therefore never share (or overwrite) a file.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import secrets
import time
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from embodiedsplat import semantics as _semantics
from embodiedsplat.io.ply import gaussians_to_ply_table, write_ply_table
from embodiedsplat.io.splat import gaussians_to_splat_records, write_splat_records

FORMATS = ("ply", "splat", "zip")
MEDIA_TYPES = {"ply": "application/octet-stream", "splat": "application/octet-stream", "zip": "application/zip"}
_PREFIX = ".export-"
STALE_AFTER_S = 3600.0  # an export file older than this was left by a response that never finished


class Export(NamedTuple):
    path: Path  # the file to serve (remove it once sent)
    filename: str  # the download name
    media_type: str
    codebook_size: int


def sweep_stale(out_dir: Path, now: float | None = None) -> int:
    """Remove export files left behind (client gone before the response finished); returns how many."""
    now = time.time() if now is None else now
    removed = 0
    for p in out_dir.glob(f"{_PREFIX}*"):
        with contextlib.suppress(OSError):
            if now - p.stat().st_mtime > STALE_AFTER_S:
                p.unlink()
                removed += 1
    return removed


def build_export(session, sid: str, out_dir: Path, format: str, semantics: bool = False, sh_degree: int = 0
                 ) -> Export:
    """Write the session's map as ``format`` (see :data:`FORMATS`) to a new file in ``out_dir``.

    ``semantics``: the PLY carries ``confidence`` / ``sem_idx_*`` / ``sem_w_*`` (always so in the zip).
    ``sh_degree``: zero ``f_rest`` coefficients up to this degree in the PLY (ply and zip).
    """
    if format not in FORMATS:
        raise ValueError(f"format: got {format!r}, expected one of {FORMATS}")
    with session.lock:
        g = session.mapper.gaussians()
        if format == "splat":
            body = gaussians_to_splat_records(g)
        else:
            body = gaussians_to_ply_table(g, semantics=semantics or format == "zip", sh_degree=sh_degree)
        codebook = _semantics.as_float32(g.codebook).detach().cpu().numpy()  # a copy: the map may change after the lock
        meta = {"session_id": sid, "num_gaussians": len(g), "codebook_size": int(codebook.shape[0]),
                "embedding_space": session.embedding_space, "sh_degree": sh_degree}
    out_dir.mkdir(parents=True, exist_ok=True)
    sweep_stale(out_dir)
    path = out_dir / f"{_PREFIX}{sid}-{secrets.token_hex(8)}.{format}"
    try:
        with open(path, "xb") as f:
            if format == "splat":
                write_splat_records(f, body)
            elif format == "ply":
                write_ply_table(f, body)
            else:
                _write_zip(f, body, codebook, meta)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        raise
    return Export(path, f"{sid}.{format}", MEDIA_TYPES[format], meta["codebook_size"])


def _write_zip(f, table: np.ndarray, codebook: np.ndarray, meta: dict) -> None:
    """``point_cloud.ply`` (with semantics) + ``codebook.npy`` ([K, D] float32) + ``meta.json``, stored."""
    npy = io.BytesIO()
    np.save(npy, codebook)
    with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED) as z:
        with z.open("point_cloud.ply", "w", force_zip64=table.nbytes > (1 << 30)) as member:
            write_ply_table(member, table)
        z.writestr("codebook.npy", npy.getvalue())
        z.writestr("meta.json", json.dumps(meta, indent=2))


__all__ = ["FORMATS", "MEDIA_TYPES", "Export", "build_export", "sweep_stale"]
