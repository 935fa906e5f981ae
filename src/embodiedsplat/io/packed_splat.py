"""Compact 16-byte splats: the layout of Spark's ``PackedSplats`` (``@sparkjsdev/spark`` 2.x), what the
``/viewer`` page reads the live map in (half the bytes of ``.splat``, and no decoding in the browser:
the page hands the words to Spark as they arrive).

One record = 4 little-endian uint32 words per Gaussian, no header:

    word 0   r | g << 8 | b << 16 | alpha << 24     uint8 each, round(255 * v)
    word 1   fp16(x - ox) | fp16(y - oy) << 16      centre relative to an origin (sent beside the records)
    word 2   fp16(z - oz) | quat_u << 16 | quat_v << 24
    word 3   s_x | s_y << 8 | s_z << 16 | quat_angle << 24

- Scales: ``s = clip(round((ln sigma - LN_SCALE_MIN) * 254 / (LN_SCALE_MAX - LN_SCALE_MIN)) + 1, 1, 255)``,
  0 for sigma < exp(-30): sigma in [6.1e-6, 8103] is kept within a factor exp(+-21 / 508) (+-4.2 %).
- Rotation: Spark's "octahedral xy 8+8, angle 8": q = (w, x, y, z) normalised with w >= 0, angle
  theta = 2 acos(w) in 256 steps over [0, pi], the axis on the octahedron in 8 + 8 bits; the decoded
  rotation is within ``MAX_ROTATION_ERROR_DEG`` of the float one (the round-trip test measures it).
- Centres: float16 of the offset from ``origin`` (:func:`packed_origin`: the map's bounding-box centre
  snapped to a coarse grid, so it rarely moves while the map grows): error <= 2^-11 |x - o| (half a
  float16 step), e.g. <= 2.4 mm anywhere in a 10 m room around its centre.

Colours and opacity are those of ``.splat`` (the same rounding of the same clipped values).
"""

from __future__ import annotations

import numpy as np

from .ply import view_arrays

LN_SCALE_MIN = -12.0  # Spark 2.x defaults (its shaders' LN_SCALE_MIN / LN_SCALE_MAX)
LN_SCALE_MAX = 9.0
LN_SCALE_ZERO = -30.0  # sigma below exp(-30): scale byte 0 (a flat axis)
MAX_ROTATION_ERROR_DEG = 3.0  # bound on the rotation error of the 8+8+8-bit quaternion (measured ~2.2)
PACKED_DTYPE = np.dtype("<u4")  # 4 per Gaussian


def packed_origin(means: np.ndarray) -> np.ndarray:
    """[3] float64 origin of the centres ``means`` [M, 3]: the bounding-box centre rounded to a multiple of
    g = the smallest power of two >= the box's largest side (at least 1): stable while the map grows
    inside the same grid cell; every centre is within 1.5 g of it (offsets far below float16's 65504)."""
    if len(means) == 0:
        return np.zeros(3)
    m = np.asarray(means, np.float32)
    lo, hi = np.nan_to_num(m.min(axis=0).astype(np.float64)), np.nan_to_num(m.max(axis=0).astype(np.float64))
    side = float(np.max(hi - lo))
    g = 2.0 ** np.ceil(np.log2(max(side, 1.0)))
    return np.nan_to_num(g * np.round((lo + hi) / 2 / g))


def _u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.uint32)


def encode_quats(quats: np.ndarray) -> np.ndarray:
    """[M, 4] (w, x, y, z) -> [M] uint32 ``u | v << 8 | angle << 16`` (Spark's encodeQuatOctXy88R8; a zero
    quaternion is the identity)."""
    q = np.asarray(quats, np.float32).reshape(-1, 4)
    n = np.sqrt(np.einsum("ij,ij->i", q, q))
    zero = ~(n > 0)  # also NaN
    k = np.where(q[:, 0] < 0, -1.0, 1.0).astype(np.float32) / np.where(zero, 1.0, n)  # unit, w >= 0
    w = np.where(zero, 1.0, np.clip(q[:, 0] * k, -1.0, 1.0))
    xyz = np.where(zero[:, None], 0.0, q[:, 1:] * k[:, None])
    theta = 2.0 * np.arccos(w)
    # the axis's octahedral xy = xyz.xy / |xyz|_1 (the axis normalisation cancels); no axis: (1, 0, 0)
    l1 = np.abs(xyz).sum(axis=1)
    none = np.sqrt(np.einsum("ij,ij->i", xyz, xyz)) < 1e-6
    l1 = np.where(none, 1.0, l1)
    px = np.where(none, 1.0, xyz[:, 0] / l1)
    py = np.where(none, 0.0, xyz[:, 1] / l1)
    neg = (xyz[:, 2] < 0) & ~none
    fx = (1 - np.abs(py)) * np.where(px >= 0, 1.0, -1.0)
    fy = (1 - np.abs(px)) * np.where(py >= 0, 1.0, -1.0)
    px, py = np.where(neg, fx, px), np.where(neg, fy, py)
    return _u8((px * 0.5 + 0.5) * 255) | _u8((py * 0.5 + 0.5) * 255) << 8 | _u8(theta * (255 / np.pi)) << 16


def decode_quats(code: np.ndarray) -> np.ndarray:
    """[M] uint32 of :func:`encode_quats` -> [M, 4] unit (w, x, y, z) (Spark's decodeQuatOctXy88R8)."""
    c = np.asarray(code, np.uint32)
    fx = (c & 255) / 255.0 * 2 - 1
    fy = (c >> 8 & 255) / 255.0 * 2 - 1
    fz = 1 - (np.abs(fx) + np.abs(fy))
    t = np.maximum(-fz, 0)
    fx = fx + np.where(fx >= 0, -t, t)
    fy = fy + np.where(fy >= 0, -t, t)
    axis = np.stack([fx, fy, fz], axis=1)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    half = (c >> 16 & 255) / 255.0 * np.pi / 2
    return np.concatenate([np.cos(half)[:, None], axis * np.sin(half)[:, None]], axis=1)


def encode_scales(scales: np.ndarray) -> np.ndarray:
    """[M, 3] linear sigma -> [M, 3] uint32 bytes (see the module docstring)."""
    s = np.asarray(scales, np.float32)
    with np.errstate(invalid="ignore"):
        ln = np.log(np.maximum(s, np.float32(np.exp(LN_SCALE_ZERO))))
    k = np.clip(np.rint((ln - LN_SCALE_MIN) * np.float32(254 / (LN_SCALE_MAX - LN_SCALE_MIN))) + 1, 1, 255)
    return np.where(s < np.exp(LN_SCALE_ZERO), 0, np.nan_to_num(k, nan=1)).astype(np.uint32)


def decode_scales(k: np.ndarray) -> np.ndarray:
    """[M, 3] scale bytes -> [M, 3] sigma (0 for byte 0)."""
    k = np.asarray(k, np.float64)
    return np.where(k == 0, 0.0, np.exp(LN_SCALE_MIN + (k - 1) * ((LN_SCALE_MAX - LN_SCALE_MIN) / 254)))


def gaussians_to_packed(view, origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``GaussianView`` -> ([M, 4] ``<u4`` words in the map's own order, [3] float64 origin).

    Args:
        view: object with ``means`` [M, 3], ``scales`` [M, 3] (linear sigma), ``quats`` [M, 4] (w, x, y, z),
            ``opacities`` [M], ``colors`` [M, 3] in [0, 1].
        origin: [3] the centres' origin (default :func:`packed_origin` of the means).
    """
    a = view_arrays(view)
    m = a["means"].shape[0]
    o = packed_origin(a["means"]) if origin is None else np.asarray(origin, np.float64).reshape(3)
    half = (a["means"].astype(np.float64) - o).astype(np.float16).view(np.uint16).astype(np.uint32)  # [M, 3]
    rgb = _u8(255.0 * np.clip(a["colors"].astype(np.float64), 0, 1))  # as .splat: float64, round half even
    alpha = _u8(255.0 * np.clip(a["opacities"].astype(np.float64), 0, 1))
    quat = encode_quats(a["quats"])
    sc = encode_scales(a["scales"])
    out = np.empty((m, 4), PACKED_DTYPE)
    out[:, 0] = rgb[:, 0] | rgb[:, 1] << 8 | rgb[:, 2] << 16 | alpha << 24
    out[:, 1] = half[:, 0] | half[:, 1] << 16
    out[:, 2] = half[:, 2] | (quat & 0xFFFF) << 16
    out[:, 3] = sc[:, 0] | sc[:, 1] << 8 | sc[:, 2] << 16 | (quat >> 16) << 24
    return out, o


def packed_to_arrays(words: np.ndarray, origin: np.ndarray) -> dict[str, np.ndarray]:
    """[M, 4] words + [3] origin -> ``means`` [M, 3], ``scales`` [M, 3], ``quats`` [M, 4] (w, x, y, z),
    ``opacities`` [M], ``colors`` [M, 3] (float64): what a reader of the records draws."""
    w = np.asarray(words, np.uint32).reshape(-1, 4)
    half = np.stack([w[:, 1] & 0xFFFF, w[:, 1] >> 16, w[:, 2] & 0xFFFF], axis=1).astype(np.uint16)
    rgba = np.stack([w[:, 0] >> s & 255 for s in (0, 8, 16, 24)], axis=1) / 255.0
    return {"means": half.view(np.float16).astype(np.float64) + np.asarray(origin, np.float64),
            "scales": decode_scales(np.stack([w[:, 3] >> s & 255 for s in (0, 8, 16)], axis=1)),
            "quats": decode_quats((w[:, 2] >> 16) | (w[:, 3] >> 24) << 16),
            "opacities": rgba[:, 3], "colors": rgba[:, :3]}


__all__ = ["LN_SCALE_MAX", "LN_SCALE_MIN", "MAX_ROTATION_ERROR_DEG", "PACKED_DTYPE", "decode_quats", "decode_scales",
           "encode_quats", "encode_scales", "gaussians_to_packed", "packed_origin", "packed_to_arrays"]
