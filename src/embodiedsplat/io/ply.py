"""3D Gaussian Splatting PLY in the INRIA layout (what SuperSplat, gsplat and the reference viewers read).

Vertex properties, all little-endian float32 unless noted, pre-activation as the INRIA trainer stores them:

    x y z  nx ny nz  f_dc_0 f_dc_1 f_dc_2  opacity  scale_0 scale_1 scale_2  rot_0 rot_1 rot_2 rot_3

- ``f_dc`` = (rgb - 0.5) / SH_C0 (degree-0 spherical harmonics; no ``f_rest_*`` since the map is view-independent),
- ``opacity`` = logit(alpha), ``scale_i`` = log(sigma_i), ``rot`` = quaternion w, x, y, z (not normalised by readers),
- ``nx ny nz`` are zeros (unused by 3DGS readers, kept for the layout).

With ``semantics=True`` the EmbodiedSplat caches follow as extra properties that 3DGS readers ignore:
``confidence`` (float32), ``sem_idx_0..L-2`` (int32 codebook ids, -1 when the slot's weight is 0) and
``sem_w_0..L-2`` (float32 raw weights). The codebook ([K, D] unit rows, row k = id k) is written
alongside by the caller (see :func:`write_ply`'s ``codebook_path``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ..errors import StateError

SH_C0 = 0.28209479177387814
_BASE = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
         "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
_PLY_TYPES = {"f4": "float", "i4": "int", "u1": "uchar", "f8": "double", "i8": "int64"}


def _np(t) -> np.ndarray:
    return t.detach().to("cpu").numpy() if isinstance(t, torch.Tensor) else np.asarray(t)


def gaussians_to_ply_table(view, semantics: bool = True, eps: float = 1e-6) -> np.ndarray:
    """A structured [M] numpy array with the PLY vertex properties of a ``GaussianView``.

    Args:
        view: object with ``means`` [M, 3], ``scales`` [M, 3] (linear sigma), ``quats`` [M, 4] (w, x, y, z),
            ``opacities`` [M] in (0, 1), ``colors`` [M, 3] in [0, 1]; with ``semantics`` also
            ``confidence`` [M], ``sem_idx`` [M, L-1] int, ``sem_w`` [M, L-1] float.
    """
    means = _np(view.means).astype(np.float32).reshape(-1, 3)
    m = means.shape[0]
    fields = {
        "scales": (_np(view.scales), (m, 3)), "quats": (_np(view.quats), (m, 4)),
        "opacities": (_np(view.opacities), (m,)), "colors": (_np(view.colors), (m, 3)),
    }
    for name, (arr, shape) in fields.items():
        if tuple(arr.shape) != shape:
            raise StateError(f"gaussians.{name}: got shape {tuple(arr.shape)}, expected {shape}")
    scales, quats, alpha, colors = (fields[k][0].astype(np.float32) for k in fields)
    cols = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4"),
            ("f_dc_0", "f4"), ("f_dc_1", "f4"), ("f_dc_2", "f4"), ("opacity", "f4"),
            ("scale_0", "f4"), ("scale_1", "f4"), ("scale_2", "f4"),
            ("rot_0", "f4"), ("rot_1", "f4"), ("rot_2", "f4"), ("rot_3", "f4")]
    sem_idx = sem_w = None
    if semantics:
        # an empty map is [0, L-1]: reshape(0, -1) cannot infer the slot count, so keep a 2-D shape as it is
        sem_idx, sem_w = (a if a.ndim == 2 else a.reshape(m, -1) for a in (_np(view.sem_idx), _np(view.sem_w)))
        sem_idx, sem_w = sem_idx.astype(np.int32), sem_w.astype(np.float32)
        slots = sem_idx.shape[1]
        cols += [("confidence", "f4")]
        cols += [(f"sem_idx_{i}", "i4") for i in range(slots)] + [(f"sem_w_{i}", "f4") for i in range(slots)]
    table = np.zeros(m, dtype=np.dtype(cols).newbyteorder("<"))
    for i, axis in enumerate("xyz"):
        table[axis] = means[:, i]
    f_dc = (colors - 0.5) / SH_C0
    a = np.clip(alpha, eps, 1.0 - eps)
    logit = np.log(a) - np.log1p(-a)
    log_s = np.log(np.maximum(scales, 1e-12))
    for i in range(3):
        table[f"f_dc_{i}"] = f_dc[:, i]
        table[f"scale_{i}"] = log_s[:, i]
    table["opacity"] = logit
    for i in range(4):
        table[f"rot_{i}"] = quats[:, i]
    if semantics:
        table["confidence"] = _np(view.confidence).astype(np.float32).reshape(m)
        live = sem_w > 0
        for i in range(sem_idx.shape[1]):
            table[f"sem_idx_{i}"] = np.where(live[:, i], sem_idx[:, i], -1)
            table[f"sem_w_{i}"] = sem_w[:, i]
    return table


def write_ply(path: str | os.PathLike, view, semantics: bool = True, codebook_path: str | os.PathLike | None = None
              ) -> Path:
    """Write a binary little-endian 3DGS PLY (and, optionally, the codebook as ``.npy`` float32 [K, D])."""
    path = Path(path)
    table = gaussians_to_ply_table(view, semantics=semantics)
    header = ["ply", "format binary_little_endian 1.0", "comment EmbodiedSplat 3DGS export (INRIA layout)",
              f"element vertex {table.shape[0]}"]
    for name in table.dtype.names:
        header.append(f"property {_PLY_TYPES[table.dtype[name].str[1:]]} {name}")
    header.append("end_header")
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(table.tobytes())
    if codebook_path is not None:
        np.save(codebook_path, _np(view.codebook).astype(np.float32))
    return path


def read_ply(path: str | os.PathLike) -> np.ndarray:
    """Read back a binary little-endian PLY written by :func:`write_ply` as a structured array."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise StateError(f"{path}: not a PLY file")
    cols, count = [], None
    inv = {v: k for k, v in _PLY_TYPES.items()}
    for line in data[:end].decode("ascii").splitlines():
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            count = int(parts[2])
        elif parts and parts[0] == "format" and parts[1] != "binary_little_endian":
            raise StateError(f"{path}: format {parts[1]} not supported, expected binary_little_endian")
        elif parts and parts[0] == "property":
            cols.append((parts[2], "<" + inv[parts[1]]))
    return np.frombuffer(data, dtype=np.dtype(cols), count=count, offset=end + len(b"end_header\n"))


__all__ = ["SH_C0", "gaussians_to_ply_table", "read_ply", "write_ply"]
