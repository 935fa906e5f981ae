"""Compact ``.splat`` export: the 32-byte record layout that web viewers (antimatter15/splat) and SuperSplat load.

One record per Gaussian, little-endian, no header (the count is ``file size / 32``):

    position  3 x float32   x, y, z (world)
    scale     3 x float32   sigma_x, sigma_y, sigma_z (linear, not log)
    rgba      4 x uint8     round(255 * [r, g, b, alpha])
    rot       4 x uint8     round(128 * q / |q| + 128) clipped to 0..255, q = (w, x, y, z)

Colour, opacity and rotation are quantised to 8 bits (colour / alpha within 0.5 / 255, each quaternion
component within 0.5 / 128 before the clip at 255 = +0.992). Records are ordered by importance,
sigma_x * sigma_y * sigma_z * alpha descending (ties keep the map's order), so a viewer that draws while
loading shows the large opaque Gaussians first. No semantics: use the PLY with ``semantics=True`` for those.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import FieldError, StateError
from ._files import Destination, open_destination
from .ply import view_arrays

SPLAT_DTYPE = np.dtype([("position", "<f4", (3,)), ("scale", "<f4", (3,)), ("rgba", "u1", (4,)),
                        ("rot", "u1", (4,))])
assert SPLAT_DTYPE.itemsize == 32


def _to_u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def splat_order(opacities: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """[M] int64 permutation of the records: importance sigma_x * sigma_y * sigma_z * alpha descending, ties
    in the map's order (``records[i]`` is Gaussian ``order[i]``; per-Gaussian values sent beside a ``.splat``
    use it too).

    Args:
        opacities: [M] alpha (clipped to [0, 1] here); scales: [M, 3] linear sigma.
    """
    alpha = np.clip(np.asarray(opacities, dtype=np.float64), 0.0, 1.0)
    importance = np.prod(np.asarray(scales, dtype=np.float64), axis=1) * alpha
    return np.argsort(-importance, kind="stable")


def gaussians_to_splat_records(view) -> np.ndarray:
    """A structured [M] array of ``SPLAT_DTYPE`` records for a ``GaussianView``, most important first.

    Args:
        view: object with ``means`` [M, 3], ``scales`` [M, 3] (linear sigma), ``quats`` [M, 4] (w, x, y, z),
            ``opacities`` [M] in (0, 1), ``colors`` [M, 3] in [0, 1].
    """
    a = view_arrays(view)
    m = a["means"].shape[0]
    alpha = np.clip(a["opacities"].astype(np.float64), 0.0, 1.0)
    order = splat_order(a["opacities"], a["scales"])
    q = a["quats"].astype(np.float64)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norm > 0, q / np.where(norm > 0, norm, 1.0), np.array([1.0, 0.0, 0.0, 0.0]))  # 0 -> identity
    rec = np.empty(m, dtype=SPLAT_DTYPE)
    rec["position"] = a["means"][order]
    rec["scale"] = a["scales"][order]
    rec["rgba"] = _to_u8(255.0 * np.concatenate([np.clip(a["colors"], 0, 1), alpha[:, None]], axis=1)[order])
    rec["rot"] = _to_u8(128.0 * q[order] + 128.0)
    return rec


def write_splat_records(dest: Destination, records: np.ndarray) -> None:
    """Write records from :func:`gaussians_to_splat_records` to a path (atomically) or a binary file."""
    if records.dtype != SPLAT_DTYPE:
        raise FieldError("records", f"got dtype {records.dtype}, expected SPLAT_DTYPE")
    with open_destination(dest) as f:
        f.write(records.tobytes())


def write_splat(dest: Destination, view) -> Destination:
    """Write a ``.splat`` file (see the module docstring) to a path (atomically) or a binary file object."""
    write_splat_records(dest, gaussians_to_splat_records(view))
    return dest


def read_splat(path: str | os.PathLike) -> np.ndarray:
    """The records of a ``.splat`` file as a structured [M] ``SPLAT_DTYPE`` array."""
    with open(path, "rb") as f:
        data = f.read()
    if len(data) % SPLAT_DTYPE.itemsize:
        raise StateError(f"{path}: {len(data)} bytes is not a whole number of 32-byte .splat records")
    return np.frombuffer(data, dtype=SPLAT_DTYPE)


__all__ = ["SPLAT_DTYPE", "gaussians_to_splat_records", "read_splat", "splat_order", "write_splat", "write_splat_records"]
