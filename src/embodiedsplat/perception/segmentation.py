"""Class-agnostic 2D segmenters: geometric (RGB-D) and colour-only.

No learned mask model exists offline here (see MODELS.md), so instances come from geometry:
depth jumps and surface-normal creases (concave creases, or any sharp crease) cut the image into
smooth surface patches; connected components of the remaining pixels are the segments; small
ones are absorbed into their neighbours; pixels without depth stay unlabelled (-1). Where a
patch is planar (a poster on a wall, a book on a table) an optional colour over-segmentation
(Felzenszwalb, scikit-image) splits it further. Everything is deterministic.

Segmentation runs at a working resolution (longer side ``max_side``) on the CPU with numpy /
scipy and the labels are upsampled (nearest) to the frame: instance masks are needed at
object scale, not at pixel scale, and sensor depth is noisy at pixel scale anyway.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ConfigError
from ..frame import Frame

__all__ = ["GeometricSegmenter", "ColorSegmenter", "compact_labels"]


def compact_labels(labels: np.ndarray) -> np.ndarray:
    """Relabel the ids >= 0 that occur to 0..M-1, keeping their order; negatives become -1.

    O(N) (a bincount, no sort). Args: labels [H, W] integer. Returns [H, W] int64.
    """
    lab = labels.astype(np.int64, copy=False)
    valid = lab >= 0
    if not valid.any():
        return np.full(lab.shape, -1, dtype=np.int64)
    present = np.bincount(lab[valid]) > 0
    remap = np.cumsum(present) - 1  # old id -> new id (for present ids)
    return np.where(valid, remap[np.maximum(lab, 0)], -1).astype(np.int64)


def _working_grid(H: int, W: int, max_side: int) -> tuple[int, np.ndarray, np.ndarray]:
    """Integer subsampling factor s and the full-res -> working-res row/column index maps."""
    s = max(1, math.ceil(max(H, W) / max_side))
    h, w = math.ceil(H / s), math.ceil(W / s)
    rows = np.minimum(np.arange(H) // s, h - 1)
    cols = np.minimum(np.arange(W) // s, w - 1)
    return s, rows, cols


def _absorb_small(labels: np.ndarray, valid: np.ndarray, min_area: int, max_segments: int) -> np.ndarray:
    """Drop segments below ``min_area`` pixels (and beyond the ``max_segments`` largest), then
    give every valid unlabelled pixel the label of its nearest surviving segment.

    Args:
        labels: [h, w] int64, 0 = unlabelled, 1..N segments (ndimage.label convention).
        valid: [h, w] bool, pixels that must end up labelled.
    Returns:
        [h, w] int64, -1 outside ``valid``; compacted 0..M-1 inside.
    """
    from scipy import ndimage

    area = np.bincount(labels.reshape(-1), minlength=1)
    area[0] = 0
    keep = area >= min_area
    if keep.sum() > max_segments:
        order = np.argsort(-area, kind="stable")
        keep[:] = False
        keep[order[:max_segments]] = True
    keep[0] = False
    if not keep.any():  # nothing large enough: the whole valid area is one segment
        return np.where(valid, 0, -1).astype(np.int64)
    lab = np.where(keep[labels], labels, 0)
    hole = lab == 0
    if (hole & valid).any():
        _, (ri, ci) = ndimage.distance_transform_edt(hole, return_indices=True)
        lab = lab[ri, ci]
    return compact_labels(np.where(valid & (lab > 0), lab, -1))


def _box_mean(x: np.ndarray, w: np.ndarray, radius: int) -> np.ndarray:
    """Hole-aware box filter: mean of ``x`` over valid (``w`` > 0) pixels in a (2r+1)^2 window."""
    from scipy import ndimage

    if radius <= 0:
        return x
    size = 2 * radius + 1
    num = ndimage.uniform_filter(x * w, size=size, mode="nearest")
    den = ndimage.uniform_filter(w, size=size, mode="nearest")
    return np.where(den > 1e-6, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)


@dataclass
class GeometricSegmenter:
    """RGB-D segmentation from depth and surface-normal discontinuities.

    Args:
        max_side: longer side of the working resolution (pixels); labels are upsampled.
        depth_min, depth_max: depth (m) outside [depth_min, depth_max] is a hole (-1).
        depth_jump: relative depth step ``|z_p - z_q| > depth_jump * min(z_p, z_q)`` between
            4-neighbours (at working resolution) is an edge.
        concave_deg: a concave crease sharper than this (degrees) is an edge.
        convex_deg: a convex crease sharper than this (degrees) is an edge (table rims).
        crease_ref_depth: beyond this depth (m) both crease angles grow linearly with depth,
            following the sensor's normal noise (0 = fixed angles).
        normal_step: pixel offset (working resolution) of the central differences for normals
            and of the crease test.
        smooth: radius of the hole-aware box filter applied to depth before normals.
        min_area: segments smaller than this fraction of the working image are absorbed.
        max_segments: at most this many segments are kept (the largest).
        color_refine: split planar segments with a Felzenszwalb colour over-segmentation.
        planar_deg, planar_fraction: a segment is planar when at least ``planar_fraction`` of its
            normals lie within ``planar_deg`` of its mean normal; only planar segments are split
            by colour.
        color_scale, color_sigma: Felzenszwalb parameters (scikit-image).
        color_min_width: colour pieces thinner than this (half-width, working-resolution pixels)
            are absorbed (strips along colour boundaries).
    """

    max_side: int = 320
    depth_min: float = 0.1
    depth_max: float = 10.0
    depth_jump: float = 0.04
    concave_deg: float = 20.0
    convex_deg: float = 60.0
    crease_ref_depth: float = 1.5
    normal_step: int = 2
    smooth: int = 1
    min_area: float = 0.0008
    max_segments: int = 255
    color_refine: bool = False
    planar_deg: float = 20.0
    planar_fraction: float = 0.7
    color_scale: float = 200.0
    color_sigma: float = 0.8
    color_min_width: float = 3.0

    def __post_init__(self) -> None:
        if self.max_side < 16:
            raise ConfigError("segmenter.max_side", f"got {self.max_side}, expected >= 16")
        if not 0 <= self.depth_min < self.depth_max:
            raise ConfigError(
                "segmenter.depth_min", f"got [{self.depth_min}, {self.depth_max}], expected 0 <= min < max"
            )
        if self.depth_jump <= 0:
            raise ConfigError("segmenter.depth_jump", f"got {self.depth_jump}, expected > 0")
        if not 0 < self.concave_deg <= 180 or not 0 < self.convex_deg <= 180:
            raise ConfigError(
                "segmenter.concave_deg", f"got {self.concave_deg}/{self.convex_deg}, expected in (0, 180]"
            )
        if self.normal_step < 1 or self.smooth < 0:
            raise ConfigError(
                "segmenter.normal_step", f"got step {self.normal_step}, smooth {self.smooth}; expected >= 1, >= 0"
            )
        if not 0 <= self.min_area < 1:
            raise ConfigError("segmenter.min_area", f"got {self.min_area}, expected a fraction in [0, 1)")
        if self.max_segments < 1:
            raise ConfigError("segmenter.max_segments", f"got {self.max_segments}, expected >= 1")

    def segment(self, frame: Frame) -> torch.Tensor:
        """Instance ids [H, W] int64 (-1 = no depth / no instance), ids 0..M-1."""
        from scipy import ndimage

        H, W = frame.height, frame.width
        s, _, _ = _working_grid(H, W, self.max_side)
        depth_full = frame.depth.cpu().numpy()
        valid_full = (depth_full > self.depth_min) & (depth_full < self.depth_max)
        z = depth_full[::s, ::s]  # nearest subsampling: never mixes depths across an edge
        valid = valid_full[::s, ::s]
        z = np.where(valid, z, 0.0).astype(np.float32)
        P, n, n_ok = self._points_normals(z, valid, frame, s)
        edge = self._edges(z, valid, P, n, n_ok)
        labels, _ = ndimage.label(~edge)
        min_area = max(1, int(self.min_area * z.size))
        labels = _absorb_small(labels.astype(np.int64), valid, min_area, self.max_segments)
        if self.color_refine:
            rgb = frame.rgb.cpu().numpy()[::s, ::s]
            labels = self._refine_color(labels, valid, rgb, n, n_ok, min_area)
        ids = np.repeat(np.repeat(labels, s, 0), s, 1)[:H, :W]  # nearest upsampling: row r -> r // s (= rows)
        # already 0..M-1 (no compact_labels pass): each labelled working pixel (r, c) is the full-resolution
        # pixel (r s, c s), which is valid, so every id survives the masking
        return torch.from_numpy(np.where(valid_full, ids, -1).astype(np.int64, copy=False))

    # --- internals (working resolution) -------------------------------------------------------

    def _rays(self, z: np.ndarray, valid: np.ndarray, frame: Frame, s: int):
        """Smoothed depth zs [h, w] float32 and the ray slopes u [w], v [h] float32 (working resolution)."""
        h, w = z.shape
        K = frame.intrinsics.scaled(1.0 / s)
        u = (np.arange(w, dtype=np.float32) - K.cx) / K.fx
        v = (np.arange(h, dtype=np.float32) - K.cy) / K.fy
        return _box_mean(z, valid.astype(np.float32), self.smooth), u, v

    def _points_normals(self, z: np.ndarray, valid: np.ndarray, frame: Frame, s: int):
        """Camera points P [h, w, 3], unit normals n [h, w, 3] facing the camera (float32) and n_ok [h, w]
        bool, by the numba kernel (bit-identical to :meth:`_points_normals_numpy`)."""
        from ._seg_kernels import points_normals

        zs, u, v = self._rays(z, valid, frame, s)
        return points_normals(np.ascontiguousarray(zs, np.float32), u, v, self.normal_step)

    def _points_normals_numpy(self, z: np.ndarray, valid: np.ndarray, frame: Frame, s: int):
        """The numpy reference of :meth:`_points_normals`."""
        zs, u, v = self._rays(z, valid, frame, s)
        P = np.stack([zs * u[None, :], zs * v[:, None], zs], axis=-1)  # [h, w, 3]
        k = self.normal_step
        dx = np.zeros_like(P)
        dy = np.zeros_like(P)
        dx[:, k:-k] = P[:, 2 * k:] - P[:, : -2 * k]
        dy[k:-k] = P[2 * k:] - P[: -2 * k]
        n = np.cross(dx, dy)
        norm = np.linalg.norm(n, axis=-1, keepdims=True)
        n = n / np.maximum(norm, 1e-12)
        n = np.where((n * P).sum(-1, keepdims=True) > 0, -n, n)  # face the camera
        return P, n.astype(np.float32), norm[..., 0] > 1e-12

    def _crease_cos(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Concave / convex crease cosine thresholds [h, w] float32 at depth ``z`` [h, w] float32."""
        # normal noise grows ~linearly with depth (depth noise ~ z^2 over a footprint ~ z):
        # beyond crease_ref_depth the angle thresholds grow with z (capped below 90 degrees)
        grow = np.maximum(1.0, z / self.crease_ref_depth) if self.crease_ref_depth > 0 else np.ones_like(z)
        cos_cc = np.cos(np.radians(np.minimum(self.concave_deg * grow, 85.0))).astype(np.float32)
        cos_cx = np.cos(np.radians(np.minimum(self.convex_deg * grow, 85.0))).astype(np.float32)
        return cos_cc, cos_cx

    def _edges(self, z, valid, P, n, n_ok) -> np.ndarray:
        """[h, w] bool: pixel touches a depth jump or a crease (or has no usable normal), by the numba
        kernel (bit-identical to :meth:`_edges_numpy`). z, P, n float32 as from :meth:`_points_normals`."""
        from ._seg_kernels import edges

        cos_cc, cos_cx = self._crease_cos(z)
        return edges(z, valid, P, n, n_ok, cos_cc, cos_cx, np.float32(self.depth_jump), self.normal_step)

    def _edges_numpy(self, z, valid, P, n, n_ok) -> np.ndarray:
        """The numpy reference of :meth:`_edges`."""
        edge = ~n_ok
        # depth jumps between 4-neighbours
        a, b = z[:, :-1], z[:, 1:]
        jump_x = np.abs(a - b) > self.depth_jump * np.minimum(a, b)
        a, b = z[:-1], z[1:]
        jump_y = np.abs(a - b) > self.depth_jump * np.minimum(a, b)
        edge[:, :-1] |= jump_x
        edge[:, 1:] |= jump_x
        edge[:-1] |= jump_y
        edge[1:] |= jump_y
        # creases between pixels normal_step apart
        k = self.normal_step
        cos_cc, cos_cx = self._crease_cos(z)
        for sl_p, sl_q in (
            ((slice(None), slice(None, -k)), (slice(None), slice(k, None))),
            ((slice(None, -k), slice(None)), (slice(k, None), slice(None))),
        ):
            np_, nq = n[sl_p], n[sl_q]
            cos = (np_ * nq).sum(-1)
            # convex when the normals diverge along the displacement: (n_p - n_q).(P_p - P_q) > 0
            convex = ((np_ - nq) * (P[sl_p] - P[sl_q])).sum(-1) > 0
            crease = np.where(convex, cos < cos_cx[sl_p], cos < cos_cc[sl_p])
            edge[sl_p] |= crease
            edge[sl_q] |= crease
        return edge | ~valid

    def _refine_color(self, labels, valid, rgb, n, n_ok, min_area: int) -> np.ndarray:
        from scipy import ndimage
        from skimage.segmentation import felzenszwalb

        m = int(labels.max()) + 1
        if m == 0:
            return labels
        inside = labels >= 0
        has_n = inside & n_ok
        lab, nn = labels[has_n], n[has_n]  # [N], [N, 3]
        mean_n = np.stack([np.bincount(lab, weights=nn[:, c], minlength=m) for c in range(3)], 1)
        mean_n /= np.maximum(np.linalg.norm(mean_n, axis=1, keepdims=True), 1e-12)
        aligned = (nn * mean_n[lab]).sum(1) > math.cos(math.radians(self.planar_deg))
        frac = np.bincount(lab, weights=aligned, minlength=m) / np.maximum(np.bincount(lab, minlength=m), 1)
        planar = frac >= self.planar_fraction  # [m]
        colour = felzenszwalb(rgb, scale=self.color_scale, sigma=self.color_sigma, min_size=min_area)
        split = inside & planar[np.maximum(labels, 0)]
        pair = np.where(split, labels.astype(np.int64) * (int(colour.max()) + 1) + colour, -1)
        pair = np.where(inside & ~split, -2 - labels, pair)  # non-planar segments stay whole
        _, inv = np.unique(pair, return_inverse=True)
        pieces = np.where(inside, inv.reshape(labels.shape) + 1, 0).astype(np.int64)
        # thin pieces (colour strips along a boundary) are absorbed: half-width < color_min_width
        border = np.zeros(pieces.shape, bool)
        border[:, 1:] |= pieces[:, 1:] != pieces[:, :-1]
        border[:, :-1] |= pieces[:, 1:] != pieces[:, :-1]
        border[1:] |= pieces[1:] != pieces[:-1]
        border[:-1] |= pieces[1:] != pieces[:-1]
        dist = ndimage.distance_transform_edt(~border)
        n_pieces = int(pieces.max())
        width = np.zeros(n_pieces + 1)
        width[1:] = ndimage.maximum(dist, pieces, np.arange(1, n_pieces + 1))
        pieces = np.where(width[pieces] >= self.color_min_width, pieces, 0)
        return _absorb_small(pieces, valid, min_area, self.max_segments)


@dataclass
class ColorSegmenter:
    """Colour-only over-segmentation (Felzenszwalb) for frames without usable depth.

    Every pixel gets an id (there is no depth to leave out). Args as in
    :class:`GeometricSegmenter` (``scale`` / ``sigma`` are Felzenszwalb's).
    """

    max_side: int = 320
    scale: float = 300.0
    sigma: float = 0.8
    min_area: float = 0.004
    max_segments: int = 255

    def __post_init__(self) -> None:
        if self.max_side < 16:
            raise ConfigError("segmenter.max_side", f"got {self.max_side}, expected >= 16")
        if self.scale <= 0 or self.sigma < 0:
            raise ConfigError("segmenter.scale", f"got scale {self.scale}, sigma {self.sigma}; expected > 0, >= 0")
        if not 0 <= self.min_area < 1:
            raise ConfigError("segmenter.min_area", f"got {self.min_area}, expected a fraction in [0, 1)")

    def segment(self, frame: Frame) -> torch.Tensor:
        """Instance ids [H, W] int64, ids 0..M-1, no -1."""
        from skimage.segmentation import felzenszwalb

        H, W = frame.height, frame.width
        s, rows, cols = _working_grid(H, W, self.max_side)
        rgb = frame.rgb.cpu().numpy()[::s, ::s]
        min_area = max(1, int(self.min_area * rgb.shape[0] * rgb.shape[1]))
        lab = felzenszwalb(rgb, scale=self.scale, sigma=self.sigma, min_size=min_area).astype(np.int64) + 1
        lab = _absorb_small(lab, np.ones(lab.shape, bool), min_area, self.max_segments)
        return torch.from_numpy(compact_labels(lab[rows[:, None], cols[None, :]]))
