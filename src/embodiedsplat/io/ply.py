"""3D Gaussian Splatting PLY in the INRIA layout (what SuperSplat, gsplat, gsply and the reference viewers read).

Vertex properties, all little-endian float32, pre-activation as the INRIA trainer stores them:

    x y z  nx ny nz  f_dc_0 f_dc_1 f_dc_2  [f_rest_0 .. f_rest_R-1]  opacity  scale_0 scale_1 scale_2  rot_0 .. rot_3

- ``f_dc`` = (rgb - 0.5) / SH_C0 (degree-0 spherical harmonics). The map is view-independent, so by default
  there is no ``f_rest_*``; ``sh_degree=d`` (1-3) adds R = 3 * ((d + 1)^2 - 1) zero ``f_rest`` coefficients for
  readers that expect a fixed degree (the INRIA reference loader wants 45, i.e. degree 3),
- ``opacity`` = logit(alpha), ``scale_i`` = log(sigma_i), ``rot`` = quaternion w, x, y, z (not normalised by readers),
- ``nx ny nz`` are zeros (unused by 3DGS readers, kept for the layout).

With ``semantics=True`` the EmbodiedSplat caches follow as extra properties: ``confidence``, ``sem_idx_0..L-2``
(codebook ids, -1 when the slot's weight is 0) and ``sem_w_0..L-2`` (raw weights). They are float32 too
(the ids are exact integers below 2^24): readers that take every property as float32 (gsply does) keep the
right stride and ignore the names they do not know. The codebook ([K, D] unit rows, row k = id k) is written
alongside by the caller (see :func:`write_ply`'s ``codebook_path``).
"""

from __future__ import annotations

import os

import numpy as np

from .. import semantics as _semantics
from ..errors import FieldError, StateError
from ._files import Destination, as_numpy, open_destination

SH_C0 = 0.28209479177387814
MAX_SEM_ID = 1 << 24  # float32 holds every integer below this exactly
_PLY_TYPES = {"f4": "float", "i4": "int", "u1": "uchar", "f8": "double", "i8": "int64"}


def view_arrays(view) -> dict[str, np.ndarray]:
    """The base 3DGS fields of a ``GaussianView`` as float32 numpy arrays, shapes checked.

    Returns ``means`` [M, 3], ``scales`` [M, 3] (linear sigma), ``quats`` [M, 4] (w, x, y, z),
    ``opacities`` [M] in (0, 1) and ``colors`` [M, 3] in [0, 1].
    """
    means = as_numpy(view.means).astype(np.float32).reshape(-1, 3)
    m = means.shape[0]
    out = {"means": means}
    for name, shape in (("scales", (m, 3)), ("quats", (m, 4)), ("opacities", (m,)), ("colors", (m, 3))):
        arr = as_numpy(getattr(view, name))
        if tuple(arr.shape) != shape:
            raise StateError(f"gaussians.{name}: got shape {tuple(arr.shape)}, expected {shape}")
        out[name] = arr.astype(np.float32)
    return out


def _rest_count(sh_degree: int) -> int:
    if isinstance(sh_degree, bool) or not isinstance(sh_degree, int) or not 0 <= sh_degree <= 3:
        raise FieldError("sh_degree", f"got {sh_degree!r}, expected an int in 0..3")
    return 3 * ((sh_degree + 1) ** 2 - 1)


def gaussians_to_ply_table(view, semantics: bool = False, sh_degree: int = 0, eps: float = 1e-6) -> np.ndarray:
    """A structured [M] little-endian float32 array with the PLY vertex properties of a ``GaussianView``.

    Args:
        view: object with ``means`` [M, 3], ``scales`` [M, 3] (linear sigma), ``quats`` [M, 4] (w, x, y, z),
            ``opacities`` [M] in (0, 1), ``colors`` [M, 3] in [0, 1]; with ``semantics`` also
            ``confidence`` [M], ``sem_idx`` [M, L-1] int, ``sem_w`` [M, L-1] float.
        semantics: append ``confidence``, ``sem_idx_*`` and ``sem_w_*`` (see the module docstring).
        sh_degree: 0 (default, no ``f_rest``) to 3: zero higher-order coefficients for fixed-degree readers.
        eps: alpha is clipped to [eps, 1 - eps] before the logit (finite for alpha 0 or 1).
    """
    a = view_arrays(view)
    m = a["means"].shape[0]
    rest = _rest_count(sh_degree)
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(rest)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    if semantics:
        sem_idx = as_numpy(view.sem_idx).astype(np.int64)
        sem_w = as_numpy(view.sem_w).astype(np.float32)
        if sem_idx.ndim != 2 or sem_idx.shape[0] != m:
            raise StateError(f"gaussians.sem_idx: got shape {sem_idx.shape}, expected ({m}, L-1)")
        if sem_w.shape != sem_idx.shape:
            raise StateError(f"gaussians.sem_w: got shape {sem_w.shape}, expected {sem_idx.shape} like sem_idx")
        if sem_idx.size and (sem_idx.min() < -1 or sem_idx.max() >= MAX_SEM_ID):
            raise StateError(f"gaussians.sem_idx: ids in [{sem_idx.min()}, {sem_idx.max()}], "
                             f"expected below {MAX_SEM_ID} to stay exact in float32")
        slots = sem_idx.shape[1]
        names += ["confidence"] + [f"sem_idx_{i}" for i in range(slots)] + [f"sem_w_{i}" for i in range(slots)]
    table = np.zeros(m, dtype=np.dtype([(n, "<f4") for n in names]))
    for i, axis in enumerate("xyz"):
        table[axis] = a["means"][:, i]
    f_dc = (a["colors"] - 0.5) / SH_C0
    alpha = np.clip(a["opacities"].astype(np.float64), eps, 1.0 - eps)
    logit = np.log(alpha) - np.log1p(-alpha)
    log_s = np.log(np.maximum(a["scales"], 1e-12))
    for i in range(3):
        table[f"f_dc_{i}"] = f_dc[:, i]
        table[f"scale_{i}"] = log_s[:, i]
    table["opacity"] = logit
    for i in range(4):
        table[f"rot_{i}"] = a["quats"][:, i]
    if semantics:
        table["confidence"] = as_numpy(view.confidence).astype(np.float32).reshape(m)
        live = sem_w > 0
        for i in range(slots):
            table[f"sem_idx_{i}"] = np.where(live[:, i], sem_idx[:, i], -1)
            table[f"sem_w_{i}"] = sem_w[:, i]
    return table


def ply_header(table: np.ndarray) -> bytes:
    """The ASCII header of a binary little-endian PLY holding ``table`` as its vertex element."""
    lines = ["ply", "format binary_little_endian 1.0", "comment EmbodiedSplat 3DGS export (INRIA layout)",
             f"element vertex {table.shape[0]}"]
    for name in table.dtype.names:
        lines.append(f"property {_PLY_TYPES[table.dtype[name].str[1:]]} {name}")
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def write_ply_table(dest: Destination, table: np.ndarray) -> None:
    """Write a table from :func:`gaussians_to_ply_table` as a PLY to a path (atomically) or a binary file."""
    with open_destination(dest) as f:
        f.write(ply_header(table))
        f.write(table.tobytes())


def write_ply(dest: Destination, view, semantics: bool = False, sh_degree: int = 0,
              codebook_path: str | os.PathLike | None = None) -> Destination:
    """Write a binary little-endian 3DGS PLY (and, optionally, the codebook as ``.npy`` float32 [K, D]).

    ``dest`` is a path (written to a unique temporary file, then renamed: concurrent writers and readers never
    see a torn file) or a writable binary file object. ``semantics`` and ``sh_degree``: see
    :func:`gaussians_to_ply_table`. Returns ``dest``.
    """
    write_ply_table(dest, gaussians_to_ply_table(view, semantics=semantics, sh_degree=sh_degree))
    if codebook_path is not None:
        np.save(codebook_path, as_numpy(_semantics.as_float32(view.codebook)).astype(np.float32))
    return dest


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
            if parts[1] not in inv:
                raise StateError(f"{path}: property type {parts[1]!r} not supported")
            cols.append((parts[2], "<" + inv[parts[1]]))
    if count is None:
        raise StateError(f"{path}: no vertex element")
    return np.frombuffer(data, dtype=np.dtype(cols), count=count, offset=end + len(b"end_header\n"))


__all__ = ["SH_C0", "gaussians_to_ply_table", "ply_header", "read_ply", "view_arrays", "write_ply",
           "write_ply_table"]
