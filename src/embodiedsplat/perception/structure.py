"""A geometric prior for room structure: floor, walls, ceiling and support surfaces from depth + gravity.

Not learned recognition: a documented rule set on the geometry of each segment, used because the
embedded image model (ImageNet-1k) has no class for the surfaces that cover most of an indoor
image. Per keyframe, for each segment of the segmenter:

1. back-project the depth (working resolution, longer side ``max_side``) to world points with the
   frame's pose; normals from central differences, oriented towards the camera;
2. "up" is minus the gravity direction (given in world coordinates, e.g. from an IMU; else
   estimated, see :class:`GravityEstimate`); a segment's orientation is the normal of its best-fit
   plane, its planarity the fraction of its points within the depth noise of that plane;
3. the floor height is the lowest height, at least ``min_floor_drop`` below the camera, where
   up-facing pixels pile up (a histogram accumulated over all keyframes so far);
4. rules (heights above the floor; standard furniture heights, not fitted to any scene):

   ============  =======================================================================
   floor         up-facing, within ``floor_tol`` of the floor height
   table         up-facing, 0.35-0.82 m, at least ``min_support_extent`` across
   counter       up-facing, 0.82-1.05 m (kitchen worktops are 0.86-0.95 m), same extent
                 (membership is soft between the two: a top at 0.82 m is half table, half counter)
   shelf         up-facing, 1.05-2.2 m
   ceiling       down-facing, higher than ``ceiling_min`` above the floor
   wall          vertical, spanning at least ``wall_min_span`` in height, or reaching above
                 ``wall_min_top`` with ``wall_min_width`` of width
   cupboard      (``cabinet_fronts=True``) vertical, standing on the floor (bottom within 0.25 m),
                 top at 0.5-1.05 m (base units under a worktop); lower confidence
   counter       (``worktops=True``, with ``cabinet_fronts``) also an up-facing strip too narrow
                 for a support top (``worktop_min_extent`` across) when it lies 0-``worktop_rise`` m
                 above the top of base-unit fronts seen so far (their 95th height percentile, a few
                 cm below the edge, plus the worktop's thickness): a worktop sits on its base
                 units, and a dark worktop returns depth only in strips
   chair         (``chairs=True``) an up-facing seat at 0.38-0.55 m, 0.25-0.6 m across, or a
                 vertical back 0.25-0.65 m wide whose bottom is 0.3-0.65 m and top 0.7-1.1 m
                 above the floor (standard chair dimensions), not in a known front's plane
   ============  =======================================================================

   A cupboard candidate in the plane of a wall of the same frame, or whose plane goes on above its
   top edge (a wall under a wall shelf), is wall, and is not remembered as a base unit.

4b. :meth:`StructurePrior.split` (before the rules, ``split_worktops=True``) carves pixels out of
   the segmenter's segments by where they lie on the base units seen in earlier keyframes: within
   ``split_band`` of a front's top edge and over the unit (0-``worktop_depth`` m behind its plane):
   counter; ``sink_depth`` below that edge, inside the unit and seen through the worktop's plane
   (the ray to the camera crosses the edge's height over the unit, not in front of it): sink, since
   such a point can only be seen through an opening in the worktop.

4c. :meth:`StructurePrior.fill_depth_holes` (``fill_holes=True``, off by default) gives depth to
   sensor holes on a worktop seen in earlier keyframes: a pixel without depth whose ray meets the
   worktop's plane (the height of a base-unit front's top edge) over that unit's footprint (within its
   lateral extent, 0-``worktop_depth`` m behind its plane) takes the depth of the ray's intersection
   with the worktop's surface (the horizontal plane at the median height of the hole's sensed border
   pixels on the worktop, i.e. the worktop's own strips and edges in this frame). Only
   whole holes are filled (4-connected pixels of such rays, between ``fill_min_area`` and
   ``fill_max_area`` of the image, at most ``fill_max_segments``, the largest): a hole is filled when its
   border pixels with depth are mostly not occluders (at most ``fill_max_occluded`` of them in front of
   the unit and nearer than the worktop's height along their ray: a hole next to a chair back is the
   chair's as likely as the worktop's) and at least ``fill_min_support`` of them lie on the worktop's
   plane or at its edge (within ``split_band`` of the top height over the footprint). A dark or
   specular worktop, and an opening in it (a sink, a hob), returns no depth, so no Gaussians: this
   puts them on the plane with confidence ``fill_confidence`` (a sensed pixel has 1). Filled pixels are
   never used as evidence by the rules above; each filled hole becomes a segment of its own, labelled
   "counter" with confidence ``fill_label_confidence`` (0.6: at the default ``structure_skip`` its crop
   is not classified; the depth was put on the worktop's plane, so the label says worktop too; lower
   values blend in the crop's feature, which on the kitchen reads a steel sink as "television").
   With ``fill_walls=True`` (off by default) also holes whose rays meet a wall remembered from earlier
   keyframes within its extent, bordered mostly by that wall (within ``split_band[1]`` of its plane) and
   at most ``fill_max_occluded`` by points farther out than ``wall_mount_depth`` (what is mounted on a
   wall stands less far out): filled on the wall's plane, classified by their crop alone (a screen, a
   window: whatever hangs there).

5. a labelled segment's text-space feature is the (soft-membership weighted) text embedding of its
   class names, from the perception's own text encoder; its confidence grows with planarity and
   size and is halved while no floor has been seen.

A segment none of the rules claim keeps the image model's feature. Order-dependent by design (an
online agent knows only the frames so far): keyframes before the floor is first seen are labelled
without the rules that need it. The floor-height and gravity estimates are per map: the mapper
takes its own copy of the perception (``Perception.for_map``), so two maps never share them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import ConfigError
from ..frame import Frame
from ._seg_kernels import plane_inliers, plane_moments, prior_points_normals, split_masks

__all__ = ["STRUCTURE_CLASSES", "StructurePrior", "StructureLabels", "GravityEstimate", "check_gravity"]

STRUCTURE_CLASSES = ("floor", "wall", "ceiling", "table", "counter", "shelf", "cupboard", "sink", "chair")
"""The class names the prior can give (embedded with the perception's text encoder)."""


def check_gravity(gravity, field: str = "gravity") -> np.ndarray | None:
    """None, or a finite non-zero 3-vector -> unit float64 [3] (direction of gravity, world coordinates)."""
    if gravity is None:
        return None
    try:
        g = np.asarray(gravity, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(field, f"got {gravity!r}, expected 3 finite numbers (world coordinates)") from None
    if g.shape != (3,) or not np.isfinite(g).all() or np.linalg.norm(g) < 1e-9:
        raise ConfigError(field, f"got {gravity!r}, expected 3 finite numbers, not all zero (world coordinates)")
    return g / np.linalg.norm(g)


@dataclass
class StructureLabels:
    """What the prior said about one keyframe's segments.

    Attributes:
        label: [M] int64 index into :data:`STRUCTURE_CLASSES` of the strongest class, -1 = not structure.
        confidence: [M] float32 in [0, 1] (0 where ``label`` is -1).
        weights: [M, C] float32 soft class memberships (rows sum to 1 or are 0).
        floor_height: the floor height (m, along "up") used, or None when none is known yet.
        up: [3] float64 the "up" direction used (world coordinates).
    """

    label: torch.Tensor
    confidence: torch.Tensor
    weights: torch.Tensor
    floor_height: float | None
    up: np.ndarray


class GravityEstimate:
    """Gravity from the data when no IMU gives it: the mean of the horizontal-surface normals.

    Each keyframe proposes "up" as the camera's up axis (a camera held or mounted roughly upright),
    then twice re-selects the normals within ``window_deg`` of the current estimate (floors, table
    tops and ceilings, sign-aligned) and takes their mean. The estimate is the support-weighted mean
    of the per-keyframe proposals so far, so it settles as the map grows.
    """

    def __init__(self, window_deg: float = 35.0):
        self.cos_window = math.cos(math.radians(window_deg))
        self._sum = np.zeros(3)

    def update(self, normals_world: np.ndarray, cam_to_world: np.ndarray) -> np.ndarray:
        """normals_world [N, 3] unit; returns the current unit "up" estimate (world)."""
        up = -cam_to_world[:3, 1]  # camera y points down (OpenCV axes)
        if np.linalg.norm(self._sum) > 0:
            up = self._sum / np.linalg.norm(self._sum)
        support = 0
        for _ in range(2):
            c = normals_world @ up
            sel = np.abs(c) > self.cos_window
            support = int(sel.sum())
            if support < 20:
                break
            v = (normals_world[sel] * np.sign(c[sel])[:, None]).sum(0)
            up = v / max(np.linalg.norm(v), 1e-12)
        if support >= 20:
            self._sum += up * support
        return self._sum / np.linalg.norm(self._sum) if np.linalg.norm(self._sum) > 0 else up


class FloorHeight:
    """The floor height along "up", from a histogram of up-facing pixel heights over all keyframes."""

    def __init__(self, bin_m: float = 0.02, min_fraction: float = 0.02, min_pixels: int = 150):
        self.bin = bin_m
        self.min_fraction = min_fraction
        self.min_pixels = min_pixels
        self.counts: dict[int, int] = {}

    def update(self, heights: np.ndarray, camera_height: float, min_drop: float) -> float | None:
        """heights [N] of up-facing pixels; returns the floor height or None (no floor seen yet)."""
        keys, n = np.unique(np.floor(heights / self.bin).astype(np.int64), return_counts=True)
        for k, c in zip(keys.tolist(), n.tolist(), strict=True):
            self.counts[k] = self.counts.get(k, 0) + c
        if not self.counts:
            return None
        ks = np.array(sorted(self.counts))
        cs = np.array([self.counts[k] for k in ks], dtype=np.float64)
        # mass of each 3-bin neighbourhood (a floor is thin but noisy); lowest one that is well supported
        mass = cs.copy()
        idx = {k: i for i, k in enumerate(ks.tolist())}
        for off in (-1, 1):
            mass += np.array([self.counts.get(k + off, 0) for k in ks.tolist()], dtype=np.float64)
        centre = (ks + 0.5) * self.bin
        ok = (mass >= max(self.min_pixels, self.min_fraction * cs.sum())) & (centre <= camera_height - min_drop)
        if not ok.any():
            return None
        k = ks[np.nonzero(ok)[0][0]]
        # refine within the neighbourhood: the count-weighted mean height
        near = [j for j in (k - 1, k, k + 1, k + 2) if j in idx]
        w = np.array([self.counts[j] for j in near], dtype=np.float64)
        return float(((np.array(near) + 0.5) * self.bin * w).sum() / w.sum())


@dataclass
class StructurePrior:
    """Floor / wall / ceiling / support-surface labels for segments, from depth, pose and gravity.

    Args:
        class_embeddings: [C, D] float32 unit text embeddings of :data:`STRUCTURE_CLASSES` (the
            perception's text encoder), or None to get labels only (``features`` then raises).
        gravity: direction of gravity in world coordinates (3 numbers; an IMU's), or None to estimate it.
        max_side: longer side of the working resolution.
        planar_tol: a segment is planar when the RMS distance of its points to their best-fit plane is
            below ``max(planar_tol, 2 sigma(z))`` (sigma(z) = 0.0012 + 0.0019 z^2 m, a Kinect-class
            depth noise model) for at least ``min_planar`` of its points (plane refitted on the inliers).
        level_deg: a surface is horizontal / vertical within this angle.
        floor_tol, min_floor_drop: floor band half-width (m); the floor lies at least this far below the camera.
        min_support_extent: a support top is at least this wide along its shorter side (m).
        ceiling_min, wall_min_span, wall_min_top, wall_min_width: see the module docstring (m).
        cabinet_fronts: also label base-unit fronts "cupboard" (a weaker rule, lower confidence).
        worktops, worktop_min_extent, worktop_rise: the narrow-worktop rule (module docstring).
        min_pixels: segments with fewer working-resolution pixels with depth are not labelled.
        chairs: the chair seat / back rules.
        split_worktops, split_band, worktop_depth, sink_depth: :meth:`split` (module docstring, 4b; m).
        min_split_area: a carved segment covers at least this fraction of the (split grid's) pixels.
        split_max_side: longer side of the grid :meth:`split` works on (results go back to full resolution).
        max_fronts: cap of the base-unit fronts remembered (fronts in one plane are merged).
        fill_holes, fill_min_area, fill_max_area, fill_max_occluded, fill_min_support, fill_confidence,
            fill_label_confidence, fill_max_segments: :meth:`fill_depth_holes` (module docstring, 4c).
        fill_walls, wall_mount_depth, max_walls: also fill holes enclosed by a wall seen before (4c).
    """

    class_embeddings: torch.Tensor | None = None
    gravity: object = None
    max_side: int = 128
    planar_tol: float = 0.015
    min_planar: float = 0.75
    level_deg: float = 15.0
    floor_tol: float = 0.12
    min_floor_drop: float = 0.3
    min_support_extent: float = 0.2
    ceiling_min: float = 1.8
    wall_min_span: float = 1.0
    wall_min_top: float = 1.5
    wall_min_width: float = 1.0
    cabinet_fronts: bool = True
    worktops: bool = True
    chairs: bool = True
    worktop_min_extent: float = 0.05
    worktop_rise: float = 0.12
    min_pixels: int = 30
    _gravity_est: GravityEstimate = field(default_factory=GravityEstimate, repr=False)
    _floor: FloorHeight = field(default_factory=FloorHeight, repr=False)
    _base_tops: list = field(default_factory=list, repr=False)
    """Top-edge heights above the floor (m) of the base-unit fronts seen so far (the worktop rule)."""
    split_worktops: bool = True
    split_band: tuple = (-0.02, 0.10)
    worktop_depth: float = 0.7
    sink_depth: tuple = (0.04, 0.35)
    min_split_area: float = 0.001
    split_max_side: int = 256
    max_fronts: int = 64
    fill_holes: bool = False
    fill_min_area: float = 0.001
    fill_max_area: float = 0.05
    fill_max_occluded: float = 0.25
    fill_min_support: float = 0.25
    fill_confidence: float = 0.3
    fill_label_confidence: float = 0.6
    fill_max_segments: int = 16
    fill_walls: bool = False
    wall_mount_depth: float = 0.35
    max_walls: int = 64
    _walls: list = field(default_factory=list, repr=False)
    """Walls seen so far (``fill_walls``), world coordinates: (normal [3] into the room, offset, side [3],
    lateral range (lo, hi), height range (lo, hi) along "up")."""
    # points / normals and plane fits by the numba kernels (False: the numpy references, for tests); not a field
    _fit_kernel = True
    _fronts: list = field(default_factory=list, repr=False)
    """Base-unit fronts seen so far, world coordinates: (normal [3] into the room, offset, side [3],
    lateral range (lo, hi), top height along "up") — the footprint rules of :meth:`split`."""

    def __post_init__(self) -> None:
        self.gravity = check_gravity(self.gravity, "structure.gravity")
        if self.max_side < 16:
            raise ConfigError("structure.max_side", f"got {self.max_side}, expected >= 16")
        for name in ("fill_min_area", "fill_max_area", "fill_max_occluded", "fill_min_support"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= 1):
                raise ConfigError(f"structure.{name}", f"got {v!r}, expected a fraction in [0, 1]")
        if self.fill_min_area > self.fill_max_area:
            raise ConfigError("structure.fill_min_area", f"got {self.fill_min_area!r}, expected <= fill_max_area "
                              f"({self.fill_max_area!r})")
        for name in ("fill_confidence", "fill_label_confidence"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v <= 1):
                raise ConfigError(f"structure.{name}", f"got {v!r}, expected a number in (0, 1]")
        if not (isinstance(self.fill_max_segments, int) and 1 <= self.fill_max_segments <= 64):
            raise ConfigError("structure.fill_max_segments", f"got {self.fill_max_segments!r}, expected 1..64")
        if self.class_embeddings is not None:
            e = self.class_embeddings
            if not isinstance(e, torch.Tensor) or e.ndim != 2 or e.shape[0] != len(STRUCTURE_CLASSES):
                raise ConfigError(
                    "structure.class_embeddings",
                    f"expected a [{len(STRUCTURE_CLASSES)}, D] tensor (one row per STRUCTURE_CLASSES entry)",
                )
            self.class_embeddings = F.normalize(e.float(), dim=-1)

    def fresh(self) -> StructurePrior:
        """The same rules and gravity setting with no floor-height or gravity estimate yet (a new map)."""
        return dataclasses.replace(self, _gravity_est=GravityEstimate(), _floor=FloorHeight(), _base_tops=[],
                                   _fronts=[], _walls=[])

    def set_gravity(self, gravity) -> None:
        """Use this gravity direction (world coordinates) from now on; None: estimate from the data."""
        self.gravity = check_gravity(gravity, "gravity")

    # --- geometry ---------------------------------------------------------------------------

    def _points_normals(self, frame: Frame):
        """World points [h, w, 3], world normals [h, w, 3], valid [h, w] at working resolution (float64):
        the camera-frame pass by the numba kernel (bit-identical to :meth:`_points_normals_numpy`)."""
        if not self._fit_kernel:
            return self._points_normals_numpy(frame)
        z, valid, u, v, s = self._working_depth(frame)
        P, n, ok = prior_points_normals(z, valid, u, v)
        T = frame.pose.numpy()
        R, t = T[:3, :3], T[:3, 3]
        return P @ R.T + t, n @ R.T, ok, s

    def _working_depth(self, frame: Frame):
        """Depth z [h, w] float64 at working resolution (stride s; invalid -> 0), valid [h, w], the normalised
        pixel coordinates u [w] and v [h], and s."""
        H, W = frame.height, frame.width
        s = max(1, math.ceil(max(H, W) / self.max_side))
        z = frame.depth.numpy()[::s, ::s].astype(np.float64)
        valid = np.isfinite(z) & (z > 0.1) & (z < 10.0)
        z = np.where(valid, z, 0.0)
        K = frame.intrinsics.scaled(1.0 / s)
        h, w = z.shape
        return z, valid, (np.arange(w) - K.cx) / K.fx, (np.arange(h) - K.cy) / K.fy, s

    def _points_normals_numpy(self, frame: Frame):
        """The numpy reference of :meth:`_points_normals`."""
        z, valid, u, v, s = self._working_depth(frame)
        P = np.stack([z * u[None, :], z * v[:, None], z], axis=-1)
        dx = np.zeros_like(P)
        dy = np.zeros_like(P)
        dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
        dy[1:-1] = P[2:] - P[:-2]
        ok = valid.copy()
        ok[:, 1:-1] &= valid[:, 2:] & valid[:, :-2]
        ok[1:-1] &= valid[2:] & valid[:-2]
        ok[0] = ok[-1] = False
        ok[:, 0] = ok[:, -1] = False
        # a step in depth is not a surface: inverse depth is affine in the pixel coordinates on a
        # plane (whatever the viewing angle), so its second difference is ~0 there and large at a step
        iz = np.where(valid, 1.0 / np.maximum(z, 1e-6), 0.0)
        d2 = np.zeros_like(z)
        d2[:, 1:-1] = np.abs(iz[:, 2:] - 2 * iz[:, 1:-1] + iz[:, :-2])
        d2[1:-1] = np.maximum(d2[1:-1], np.abs(iz[2:] - 2 * iz[1:-1] + iz[:-2]))
        ok &= d2 < 0.05 * iz
        n = np.cross(dx, dy)
        norm = np.linalg.norm(n, axis=-1, keepdims=True)
        ok &= norm[..., 0] > 1e-12
        n = n / np.maximum(norm, 1e-12)
        n = np.where((n * P).sum(-1, keepdims=True) > 0, -n, n)  # face the camera
        T = frame.pose.numpy()
        R, t = T[:3, :3], T[:3, 3]
        return P @ R.T + t, n @ R.T, ok, s

    def _plane_fits(self, pts: np.ndarray, seg: np.ndarray, starts: np.ndarray, zc: np.ndarray, M: int):
        """Robust plane fits of all segments at once: points ``pts`` [N, 3] sorted by segment ``seg``
        [N] (segment m is ``starts[m]:starts[m + 1]``), ranges ``zc`` [N].

        Planar: most points within the sensor's depth noise of one plane (Kinect-like
        sigma(z) = 0.0012 + 0.0019 z^2 at the segment's median range, tolerance
        ``max(planar_tol, 2 sigma)``); the plane is refitted once on its inliers (robust to a rim or a
        mug), and a refit is kept only while at least ``max(min_pixels, half the points)`` are inliers.
        Returns mean [M, 3], covariance eigenvalues [M, 3] (ascending), eigenvectors [M, 3, 3]
        (columns) of the kept fit and the inlier fraction [M] (per-segment sums by ``bincount``)."""
        n = np.diff(starts).astype(np.float64)  # [M]
        N = len(seg)
        if N == 0:
            return np.zeros((M, 3)), np.zeros((M, 3)), np.tile(np.eye(3), (M, 1, 1)), np.zeros(M)
        zs = zc[np.lexsort((zc, seg))]  # ranges sorted within each segment
        k = np.maximum(n.astype(np.int64), 1)
        lo = np.minimum(starts[:-1] + (k - 1) // 2, N - 1)
        hi = np.minimum(starts[:-1] + k // 2, N - 1)
        z_med = 0.5 * (zs[lo] + zs[hi])  # the median (mean of the two middle ones for an even count)
        tol = np.maximum(self.planar_tol, 2.0 * (0.0012 + 0.0019 * z_med**2))[seg]
        need = np.maximum(self.min_pixels, 0.5 * n)

        if self._fit_kernel:
            seg_c, pts_c = np.ascontiguousarray(seg, np.int64), np.ascontiguousarray(pts, np.float64)

            def fit(w):
                cnt, mu, cov = plane_moments(seg_c, np.ascontiguousarray(w, np.float64), pts_c, M)
                ev, evec = np.linalg.eigh(cov)
                return mu, ev, evec, plane_inliers(seg_c, pts_c, mu, evec, tol)
        else:
            fit = _fit_numpy(seg, pts, tol, M)

        mu0, ev0, evec0, inl1 = fit(np.ones(N))
        c1 = np.bincount(seg, weights=inl1, minlength=M)
        mu1, ev1, evec1, inl2 = fit(inl1.astype(np.float64))
        c2 = np.bincount(seg, weights=inl2, minlength=M)
        go1, go2 = c1 >= need, c2 >= need  # the first / second refit kept
        mu = np.where(go1[:, None], mu1, mu0)
        ev = np.where(go1[:, None], ev1, ev0)
        evec = np.where(go1[:, None, None], evec1, evec0)
        kept = np.where(go1, np.where(go2, c2, c1), n)
        return mu, ev, evec, kept / np.maximum(n, 1.0)

    # --- rules ------------------------------------------------------------------------------

    def label(self, frame: Frame, instance_ids: torch.Tensor, carved: dict | None = None) -> StructureLabels:
        """Structure labels of the segments ``instance_ids`` [H, W] int64 (0..M-1, -1 none) of ``frame``.

        ``carved``: {segment: (class index, confidence)} of the segments :meth:`split` made for these
        ids; they take that label and skip the per-segment rules.
        """
        carved = carved or {}
        walls, fronts = [], []  # this frame's wall planes; its cupboard candidates (segment, front, top, on floor)
        M = int(instance_ids.max()) + 1 if instance_ids.numel() else 0
        C = len(STRUCTURE_CLASSES)
        Pw, nw, ok, s = self._points_normals(frame)
        ids = instance_ids.numpy()[::s, ::s]
        ok &= ids >= 0
        T = frame.pose.numpy()
        if self.gravity is not None:
            up = -self.gravity
        else:
            up = self._gravity_est.update(nw[ok], T)
        hgt = Pw @ up  # [h, w]
        cam_h = float(T[:3, 3] @ up)
        cos_level = math.cos(math.radians(self.level_deg))
        up_facing = ok & ((nw @ up) > cos_level)
        floor = self._floor.update(hgt[up_facing], cam_h, self.min_floor_drop)

        weights = np.zeros((M, C))
        conf = np.zeros(M)
        cls = {c: i for i, c in enumerate(STRUCTURE_CLASSES)}
        sin_level = math.sin(math.radians(self.level_deg))
        seg = ids[ok]
        order = np.argsort(seg, kind="stable")
        seg_sorted = seg[order]
        starts = np.searchsorted(seg_sorted, np.arange(M + 1))
        pts, nrm, hs = Pw[ok][order], nw[ok][order], hgt[ok][order]
        cam = T[:3, 3]
        strips = []  # (segment, height above floor, planarity, size) of narrow up-facing tops
        zc = np.linalg.norm(Pw - cam, axis=-1)[ok][order]  # range ~ depth, for the noise model
        fit_mu, fit_ev, fit_evec, fit_planar = self._plane_fits(pts, seg_sorted, starts, zc, M)
        for m in range(M):
            if m in carved:
                k, c = carved[m]
                weights[m, k], conf[m] = 1.0, c
                continue
            a, b = starts[m], starts[m + 1]
            if b - a < self.min_pixels:
                continue
            p = pts[a:b]
            mu, ev, evec, planar = fit_mu[m], fit_ev[m], fit_evec[m], float(fit_planar[m])
            if planar < self.min_planar:
                continue
            ev = np.maximum(ev, 0.0)
            n_mean = evec[:, 0] * (1.0 if evec[:, 0] @ (cam - mu) > 0 else -1.0)  # plane normal, towards the camera
            # the pixels' own normals must agree (a thin strip, e.g. a row of fronts seen edge-on, fits
            # planes of any orientation about its long axis)
            if float(((nrm[a:b] @ n_mean) > 0.7).mean()) < 0.5:
                continue
            c_up = float(n_mean @ up)
            h5, h50, h95 = np.percentile(hs[a:b], [5, 50, 95])
            w_m = np.zeros(C)
            base = 0.0
            if c_up > cos_level or c_up < -cos_level:  # horizontal: in-plane extents
                minor = math.sqrt(12 * ev[1])  # width of a uniform spread with that variance
                major = math.sqrt(12 * ev[2])
                if floor is not None and c_up > 0:
                    hh = h50 - floor
                    if abs(hh) <= self.floor_tol:
                        w_m[cls["floor"]], base = 1.0, 1.0
                    elif self.chairs and 0.38 <= hh <= 0.55 and minor >= 0.25 and major <= 0.6:  # a seat
                        w_m[cls["chair"]], base = 1.0, 0.5
                    elif 0.35 <= hh <= 1.05 and minor >= self.min_support_extent and major >= 1.5 * self.min_support_extent:
                        t = np.clip((hh - 0.76) / 0.12, 0.0, 1.0)  # 0.76 m: all table; 0.88 m and above: all counter
                        w_m[cls["table"]], w_m[cls["counter"]], base = 1.0 - t, t, 0.9
                    elif 1.05 < hh <= 2.2 and minor >= 0.1:
                        w_m[cls["shelf"]], base = 1.0, 0.6
                    elif 0.5 <= hh <= 1.05 and minor >= self.worktop_min_extent and major >= 0.3:
                        strips.append((m, hh, planar, b - a))
                elif floor is not None and c_up < 0 and h50 - floor >= self.ceiling_min:
                    w_m[cls["ceiling"]], base = 1.0, 0.9
            elif abs(c_up) < sin_level:  # vertical
                side = np.cross(up, n_mean)
                side /= max(np.linalg.norm(side), 1e-12)
                x = p @ side
                width = float(np.percentile(x, 95) - np.percentile(x, 5))
                span = float(h95 - h5)
                top = None if floor is None else h95 - floor
                if span >= self.wall_min_span or (
                    top is not None and top >= self.wall_min_top and width >= self.wall_min_width and span >= 0.4
                ):
                    w_m[cls["wall"]], base = 1.0, 0.9 if span >= self.wall_min_span else 0.7
                    walls.append(self._front(n_mean, mu, up, x, float(h95))[:2])
                    if self.fill_walls:
                        self._add_wall(self._front(n_mean, mu, up, x, float(h95))[:4], (float(h5), float(h95)))
                elif (self.chairs and top is not None and 0.7 <= top <= 1.1 and 0.3 <= h5 - floor <= 0.65
                      and 0.25 <= width <= 0.65 and span >= 0.15):  # a chair back: above a seat, chair-wide
                    w_m[cls["chair"]], base = 1.0, 0.5
                    if self._on_known_front(n_mean, mu, up, x):  # a base unit's side or a cut-off front
                        w_m[cls["chair"]], w_m[cls["cupboard"]] = 0.0, 1.0
                elif self.cabinet_fronts and top is not None and 0.5 <= top <= 1.05 and width >= 0.6 and span >= 0.3:
                    w_m[cls["cupboard"]], base = 1.0, 0.5
                    on_floor = h5 - floor <= 0.25  # a base unit: its top edge carries a worktop
                    fronts.append((m, self._front(n_mean, mu, up, x, float(h95)), float(top), on_floor))
            if base == 0.0:
                continue
            # confidence: inlier fraction x size (saturates at 400 working-resolution pixels)
            size = min(1.0, (b - a) / 400.0)
            c = base * planar * (0.5 + 0.5 * size)
            if floor is None:
                c *= 0.5
            weights[m] = w_m / w_m.sum()
            conf[m] = c
        # a cupboard front stands in front of a wall; a "front" in the plane of a wall seen in the same
        # frame (or whose plane goes on above its top edge: a wall under a wall shelf) is a wall
        P_ok, h_ok = Pw[ok], hgt[ok]
        for m, f, top, on_floor in fronts:
            n, off, side, (lo, hi), top_abs = f
            above = (h_ok > top_abs + 0.1) & (h_ok < top_abs + 0.6)
            lat = P_ok[above] @ side
            near = np.abs(off - P_ok[above] @ n)[(lat >= lo) & (lat <= hi)]
            if any(n @ n2 > math.cos(math.radians(10)) and abs(off - off2) < 0.1 for n2, off2 in walls) or (
                near.size >= 20 and float((near < 0.05).mean()) > 0.3
            ):
                weights[m] = 0.0
                weights[m, cls["wall"]] = 1.0
                continue
            if on_floor:
                self._base_tops.append(top)
                self._add_front(f)  # after this frame's split used the earlier ones
        if self.worktops and self.cabinet_fronts and self._base_tops:
            tops = np.asarray(self._base_tops[-256:])  # the recent fronts (a capped record)
            del self._base_tops[:-256]
            for m, hh, planar, n in strips:
                if np.any((hh - tops >= -0.02) & (hh - tops <= self.worktop_rise)):
                    weights[m] = 0.0
                    weights[m, cls["counter"]] = 1.0
                    conf[m] = 0.6 * planar * (0.5 + 0.5 * min(1.0, n / 400.0))
        label = np.where(conf > 0, weights.argmax(1), -1)
        return StructureLabels(
            torch.from_numpy(label.astype(np.int64)),
            torch.from_numpy(conf.astype(np.float32)),
            torch.from_numpy(weights.astype(np.float32)),
            floor,
            up,
        )

    @staticmethod
    def _front(n_mean: np.ndarray, mu: np.ndarray, up: np.ndarray, x: np.ndarray, top: float) -> tuple:
        """A base-unit front in world coordinates: (normal into the room [3], offset, side [3],
        (lateral lo, hi), top height along "up"); ``x`` [N] the front's points along ``side``."""
        n = n_mean - (n_mean @ up) * up
        n /= max(np.linalg.norm(n), 1e-12)
        side = np.cross(up, n)
        side /= max(np.linalg.norm(side), 1e-12)
        x = x if x.size else np.zeros(1)
        return n, float(n @ mu), side, (float(np.percentile(x, 5)), float(np.percentile(x, 95))), top

    def _add_front(self, f: tuple) -> None:
        """Merge a front into the record: the same plane (normals within 10 degrees, offsets within
        5 cm) and touching laterally (gap under 0.3 m) widens the known one; else it is appended (the
        oldest dropped beyond ``max_fronts``)."""
        n, off, side, (lo, hi), top = f
        for i, (n2, off2, side2, (lo2, hi2), top2) in enumerate(self._fronts):
            if n @ n2 > math.cos(math.radians(10)) and abs(off - off2) < 0.05:
                # lateral ranges along the known front's side axis (the two axes agree to 10 degrees)
                # the new range's ends (points off * n + x * side on its plane) along the known side axis
                a, b = sorted(x * float(side @ side2) + off * float(n @ side2) for x in (lo, hi))
                if a <= hi2 + 0.3 and b >= lo2 - 0.3:
                    self._fronts[i] = (n2, off2, side2, (min(lo2, a), max(hi2, b)), 0.5 * (top + top2))
                    return
        self._fronts.append(f)
        del self._fronts[: -self.max_fronts]

    def _add_wall(self, f: tuple, heights: tuple) -> None:
        """Remember a wall (``fill_walls``): the same plane as a known one (normals within 10 degrees,
        offsets within 5 cm) widens it; else it is appended (the oldest dropped beyond ``max_walls``)."""
        n, off, side, (lo, hi) = f
        for i, (n2, off2, side2, (lo2, hi2), (b2, t2)) in enumerate(self._walls):
            if n @ n2 > math.cos(math.radians(10)) and abs(off - off2) < 0.05:
                a, b = sorted(x * float(side @ side2) + off * float(n @ side2) for x in (lo, hi))
                span = (min(b2, heights[0]), max(t2, heights[1]))
                self._walls[i] = (n2, off2, side2, (min(lo2, a), max(hi2, b)), span)
                return
        self._walls.append((n, off, side, (lo, hi), heights))
        del self._walls[: -self.max_walls]

    def _on_known_front(self, n_mean, mu, up, x) -> bool:
        """Whether a vertical segment lies in the plane of a base-unit front seen before (within 15
        degrees and 10 cm) and within 0.3 m of its lateral extent."""
        n, off, side, (lo, hi), _ = self._front(n_mean, mu, up, x, 0.0)
        for n2, off2, side2, (lo2, hi2), _ in self._fronts:
            if n @ n2 > math.cos(math.radians(15)) and abs(off - off2) < 0.1:
                a, b = sorted(v * float(side @ side2) + off * float(n @ side2) for v in (lo, hi))
                if a <= hi2 + 0.3 and b >= lo2 - 0.3:
                    return True
        return False

    def _current_up(self) -> np.ndarray | None:
        if self.gravity is not None:
            return -self.gravity
        v = self._gravity_est._sum
        return v / np.linalg.norm(v) if np.linalg.norm(v) > 0 else None

    def split(self, frame: Frame, instance_ids: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Carve worktop and sink pixels out of the segments, by where they lie on base units seen so far.

        A worktop sits on its base units: a point whose height is within ``split_band`` of a base-unit
        front's top edge and which lies over that unit (0-``worktop_depth`` m behind the front's plane,
        within its lateral extent) is worktop, whatever segment the segmenter put it in (a dark worktop
        returns depth in speckles that the segmenter merges with the objects on it, the fronts and the
        wall). A point ``sink_depth`` below that top, inside the unit (behind its plane) and seen
        through the worktop's plane (the ray to the camera crosses the top's height over the unit, not
        in front of it) can only be seen through an opening in the worktop: a sink (or hob well).
        Uses the fronts of earlier keyframes only (the online order). Full resolution.

        Returns:
            ids [H, W] int64 (the old segments keep their numbers, minus the carved pixels; new
            segments are numbered from M up) and {new segment: (class index, confidence)}.
        """
        up = self._current_up()
        if not (self.split_worktops and self.cabinet_fronts and self._fronts) or up is None:
            return instance_ids, {}
        ids = instance_ids.numpy()
        M = int(ids.max()) + 1 if ids.size else 0
        z_full = frame.depth.numpy()
        Hf, Wf = z_full.shape
        st = max(1, math.ceil(max(Hf, Wf) / self.split_max_side))
        z = z_full[::st, ::st]
        valid = (ids[::st, ::st] >= 0) & np.isfinite(z) & (z > 0.1) & (z < 10.0)
        K = frame.intrinsics.scaled(1.0 / st)
        T = frame.pose.numpy()
        R, tw = T[:3, :3], T[:3, 3]
        Nf = np.stack([f[0] for f in self._fronts])  # [F, 3]
        off = np.array([f[1] for f in self._fronts])
        Sf = np.stack([f[2] for f in self._fronts])
        lo = np.array([f[3][0] for f in self._fronts])
        hi = np.array([f[3][1] for f in self._fronts])
        top = np.array([f[4] for f in self._fronts])
        # heights first (one dot per pixel: the ray's "up" component is affine in the pixel coordinates)
        ru = R.T @ up
        H, W = z.shape
        a = (ru[0] * (np.arange(W) - K.cx) / K.fx).astype(np.float32)
        b = (ru[1] * (np.arange(H) - K.cy) / K.fy + ru[2]).astype(np.float32)
        h_img = z * (a[None, :] + b[:, None]) + np.float32(tw @ up)
        near = valid & (h_img >= top.min() - self.sink_depth[1]) & (h_img <= top.max() + self.split_band[1])
        if not near.any():
            return instance_ids, {}
        vv, uu = np.nonzero(near)
        zz = z[vv, uu].astype(np.float64)
        P = np.stack([zz * (uu - K.cx) / K.fx, zz * (vv - K.cy) / K.fy, zz], -1) @ R.T + tw
        h = P @ up
        behind = off[None] - P @ Nf.T  # [n, F] > 0: behind the front's plane (under the worktop)
        lat = P @ Sf.T
        cam = T[:3, 3]
        hc = float(cam @ up)
        cam_behind = off - Nf @ cam  # [F]
        worktop, sink = split_masks(h, np.ascontiguousarray(behind), np.ascontiguousarray(lat), cam_behind, top,
                                    lo, hi, hc, self.split_band[0], self.split_band[1], self.worktop_depth,
                                    self.sink_depth[0], self.sink_depth[1])
        min_px = max(1, int(self.min_split_area * z.size))
        out = ids.copy()
        carved = {}
        cls = {c: i for i, c in enumerate(STRUCTURE_CLASSES)}
        zf = z_full.astype(np.float32)
        ok_full = (ids >= 0) & np.isfinite(zf)
        for mask, name, conf in ((worktop, "counter", 0.7), (sink, "sink", 0.7)):
            if int(mask.sum()) >= min_px:
                # back to full resolution: the pixels of each sampled pixel's st x st block whose depth
                # agrees with the sample's (the same surface)
                sel = np.zeros(z.shape, bool)
                sel[vv[mask], uu[mask]] = True
                big = np.repeat(np.repeat(sel, st, 0), st, 1)[:Hf, :Wf]
                zs = np.repeat(np.repeat(np.where(sel, z, 0).astype(np.float32), st, 0), st, 1)[:Hf, :Wf]
                take = big & ok_full & (np.abs(zf - zs) < 0.02 + 0.01 * zs)
                out[take] = M
                carved[M] = (cls[name], conf)
                M += 1
        if not carved:
            return instance_ids, {}
        return torch.from_numpy(out), carved

    def fill_depth_holes(self, frame: Frame):
        """Depth for the holes of ``frame`` that lie on a known worktop, or (``fill_walls``) in a known
        wall (module docstring, 4c).

        Uses the base-unit fronts and walls of earlier keyframes (the online order, as :meth:`split`).
        A pixel is a hole when its depth is 0 or not finite (no return) or its ``depth_confidence`` is
        0; any other reading is kept as it is.

        Returns:
            None when nothing is filled (the option is off, no front or wall is known yet, no hole
            qualifies), else (depth [H, W] float32: the frame's depth with the filled pixels set to the
            camera depth of their ray's intersection with the surface's plane (at the median height /
            offset of the hole's sensed border pixels on it), confidence [H, W] float32: the frame's
            confidence (1 where None) on its own pixels, ``fill_confidence`` on filled ones, components
            [H, W] int64: the filled hole of each pixel, 0..K-1, -1 elsewhere, kinds: K strings,
            "worktop" or "wall").
        """
        from scipy import ndimage

        up = self._current_up()
        fronts = self._fronts if self.cabinet_fronts else []
        walls = self._walls if self.fill_walls else []
        if not self.fill_holes or not (fronts or walls) or up is None:
            return None
        z = frame.depth.numpy().astype(np.float32)
        conf0 = frame.depth_confidence
        sensed = np.isfinite(z) & (z > 0)  # any reading counts, even one the map may not use
        valid = sensed & (z > 0.1) & (z < 10.0)  # the border pixels judged below
        if conf0 is not None:
            sensed &= conf0.numpy() > 0
            valid &= sensed
        hole = ~sensed
        if not hole.any():
            return None
        H, W = z.shape
        K = frame.intrinsics
        T = frame.pose.numpy()
        R, cam = T[:3, :3], T[:3, 3]
        hc = float(cam @ up)

        def rays(vv, uu):  # world direction per unit of camera depth, [n, 3]
            return np.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy, np.ones(len(uu))], -1) @ R.T

        def stack(items, i):
            return np.array([f[i] for f in items]) if items else np.zeros((0, 3))

        Nf, off, Sf = stack(fronts, 0), stack(fronts, 1).reshape(-1), stack(fronts, 2)
        lo, hi = np.array([f[3][0] for f in fronts]), np.array([f[3][1] for f in fronts])
        top = np.array([f[4] for f in fronts])
        Nw, offw, Sw = stack(walls, 0), stack(walls, 1).reshape(-1), stack(walls, 2)
        wlo, whi = np.array([w[3][0] for w in walls]), np.array([w[3][1] for w in walls])
        wbot, wtop = np.array([w[4][0] for w in walls]), np.array([w[4][1] for w in walls])

        def worktop_hits(r):
            """Camera depth where each ray [n, 3] meets a worktop over its unit (inf: none). The worktop
            lies up to ``split_band[1]`` above its fronts' top edge: a ray counts when it is over the
            footprint at either height (the depth is the edge's; the hole's own plane replaces it)."""
            best = np.full(len(r), np.inf)
            if not fronts:
                return best
            ru = r @ up
            for lift in (self.split_band[1], 0.0):
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = (top[None] + lift - hc) / ru[:, None]  # [n, F]
                P = cam[None, None] + t[..., None] * r[:, None]  # [n, F, 3]
                behind = off[None] - np.einsum("nfk,fk->nf", P, Nf)
                lat = np.einsum("nfk,fk->nf", P, Sf)
                ok = ((t > 0.1) & (t < 10.0) & (hc > top[None] + lift + 0.1) & (lat >= lo) & (lat <= hi)
                      & (behind >= 0) & (behind <= self.worktop_depth))
                t = np.where(ok, t, np.inf).min(1)
                best = np.where(np.isfinite(t), t, best)
            return best

        def wall_hits(r):
            """Camera depth where each ray meets a known wall within its extent (inf: none), and which wall."""
            if not walls:
                return np.full(len(r), np.inf), np.zeros(len(r), np.int64)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (offw[None] - (cam @ Nw.T)[None]) / (r @ Nw.T)  # [n, Wl]
            P = cam[None, None] + t[..., None] * r[:, None]
            lat = np.einsum("nwk,wk->nw", P, Sw)
            h = P @ up
            ok = ((t > 0.1) & (t < 10.0) & ((cam @ Nw.T) > offw)[None] & (lat >= wlo - 0.1) & (lat <= whi + 0.1)
                  & (h >= wbot - 0.1) & (h <= wtop + 0.5))
            t = np.where(ok, t, np.inf)
            return t.min(1), t.argmin(1)

        vv, uu = np.nonzero(hole)
        r_hole = rays(vv, uu)
        t_work = worktop_hits(r_hole)
        t_wall, w_idx = wall_hits(r_hole)
        work = np.isfinite(t_work)
        wall = ~work & np.isfinite(t_wall)  # a worktop in front of a wall is the worktop
        px = H * W
        out_comps = np.full((H, W), -1, np.int64)
        depth = z.copy()
        kinds: list[str] = []
        for kind, sel in (("worktop", work), ("wall", wall)):
            if not sel.any():
                continue
            cand = np.zeros((H, W), bool)
            cand[vv[sel], uu[sel]] = True
            which = np.full((H, W), -1, np.int64)
            which[vv[sel], uu[sel]] = w_idx[sel] if kind == "wall" else 0
            t_edge = np.full((H, W), np.nan)
            t_edge[vv[sel], uu[sel]] = t_work[sel] if kind == "worktop" else np.nan
            lab, n = ndimage.label(cand)
            area = np.bincount(lab.ravel(), minlength=n + 1)[1:]
            # the border: pixels with depth next to a hole (3 x 3), each given to its (largest-numbered) hole
            ring_lab = ndimage.grey_dilation(lab, size=(3, 3))
            rv, ru_ = np.nonzero(valid & (ring_lab > 0))
            rl = ring_lab[rv, ru_] - 1
            r = rays(rv, ru_)
            zr = z[rv, ru_].astype(np.float64)
            P = cam[None] + zr[:, None] * r  # [n, 3] the border's points
            if kind == "worktop":
                h = P @ up
                behind = off[None] - P @ Nf.T  # [n, F]
                lat = P @ Sf.T
                dh = h[:, None] - top[None]
                over = (lat >= lo - 0.05) & (lat <= hi + 0.05)
                on_plane = (over & (behind >= -0.05) & (behind <= self.worktop_depth)
                            & (dh >= self.split_band[0]) & (dh <= self.split_band[1])).any(1)
                with np.errstate(divide="ignore", invalid="ignore"):
                    t_cross = (top[None] - hc) / (r @ up)[:, None]  # camera depth where the ray reaches the top
                # in front of the units (in the room) and nearer than the worktop: an occluder
                occluder = ((behind < -0.05) & (zr[:, None] < t_cross - 0.05) & over).all(1)
                level = h  # the hole's plane: the median height of its supporting border
            else:
                # each hole's wall: the most common among its pixels
                lw = lab[cand] - 1
                counts = np.zeros((n, len(walls)), np.int64)
                np.add.at(counts, (lw, which[cand]), 1)
                wl = counts.argmax(1)
                nw_r = Nw[wl[rl]]
                level = np.einsum("nk,nk->n", P, nw_r)  # offset along the wall's normal
                dist = level - offw[wl[rl]]  # > 0: in front of the wall
                on_plane = np.abs(dist) <= self.split_band[1]
                occluder = dist > self.wall_mount_depth  # farther out than things mounted on a wall
            n_ring = np.bincount(rl, minlength=n)
            n_occ = np.bincount(rl, weights=occluder, minlength=n)
            n_sup = np.bincount(rl, weights=on_plane, minlength=n)
            keep = ((area >= max(1, self.fill_min_area * px)) & (area <= self.fill_max_area * px) & (n_ring > 0)
                    & (n_occ <= self.fill_max_occluded * np.maximum(n_ring, 1))
                    & (n_sup >= self.fill_min_support * np.maximum(n_ring, 1)))
            for c in np.nonzero(keep)[0]:
                sup = (rl == c) & on_plane
                hv, hu = np.nonzero(lab == c + 1)
                r_k = rays(hv, hu)
                with np.errstate(divide="ignore", invalid="ignore"):
                    if kind == "worktop":
                        lvl = float(np.median(level[sup])) if sup.any() else np.nan
                        t_k = (lvl - hc) / (r_k @ up)
                        fallback = t_edge[hv, hu]  # (no supporting border: fill_min_support 0) the fronts' edge
                    else:
                        nw_c = Nw[wl[c]]
                        o = float(np.median(level[sup])) if sup.any() else float(offw[wl[c]])
                        t_k = (o - cam @ nw_c) / (r_k @ nw_c)
                        fallback = np.full(len(hv), np.nan)
                t_k = np.where(np.isfinite(t_k) & (t_k > 0.1), t_k, fallback)
                good = np.isfinite(t_k) & (t_k > 0.1)
                kinds.append(kind)
                out_comps[hv[good], hu[good]] = len(kinds) - 1
                depth[hv[good], hu[good]] = t_k[good]
        if not kinds:
            return None
        # the cap: the largest holes
        areas = np.bincount(out_comps[out_comps >= 0], minlength=len(kinds))
        order = np.argsort(-areas, kind="stable")[: self.fill_max_segments]
        order = order[areas[order] > 0]
        remap = np.full(len(kinds) + 1, -1, np.int64)
        remap[order] = np.arange(len(order))
        comps = remap[out_comps]  # (-1 maps to the last entry, -1)
        filled = comps >= 0
        depth = np.where(filled, depth, z).astype(np.float32)
        conf = np.ones((H, W), np.float32) if conf0 is None else conf0.numpy().astype(np.float32).copy()
        conf[filled] = self.fill_confidence
        return torch.from_numpy(depth), torch.from_numpy(conf), torch.from_numpy(comps), [kinds[i] for i in order]

    def features(self, labels: StructureLabels) -> torch.Tensor:
        """[M, D] float32: the membership-weighted class text embeddings (unit; 0 rows where unlabelled)."""
        if self.class_embeddings is None:
            raise ConfigError("structure.class_embeddings", "not given: this prior gives labels only")
        f = labels.weights @ self.class_embeddings
        return F.normalize(f, dim=-1, eps=1e-12)


def split_masks_numpy(h, behind, lat, off_cam, top, lo, hi, hc, band_lo, band_hi, worktop_depth, sink_lo, sink_hi):
    """The numpy reference of :func:`._seg_kernels.split_masks` (the per-pixel tests of
    :meth:`StructurePrior.split`): h [n], behind / lat [n, F], off_cam / top / lo / hi [F] float64."""
    dh = h[:, None] - top[None]
    over = (lat >= lo - 0.05) & (lat <= hi + 0.05)
    worktop = (over & (behind >= -0.05) & (behind <= worktop_depth) & (dh >= band_lo) & (dh <= band_hi)).any(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (top[None] - hc) / (h[:, None] - hc)  # where the ray camera -> point crosses the top's height
    cross_behind = off_cam[None] + t * (behind - off_cam[None])  # "behind" of that crossing
    inside = (lat >= lo) & (lat <= hi) & (behind >= 0.1) & (behind <= worktop_depth - 0.05)
    sink = (inside & (dh <= -sink_lo) & (dh >= -sink_hi) & (hc > top[None]) & (cross_behind >= 0.05)).any(1)
    on_front = ((lat >= lo) & (lat <= hi) & (np.abs(behind) < 0.05) & (dh < 0.05)).any(1)
    return worktop, sink & ~on_front & ~worktop


def _fit_numpy(seg, pts, tol, M):
    """The numpy reference of the plane fit (:func:`._seg_kernels.plane_moments` + ``eigh`` +
    :func:`._seg_kernels.plane_inliers`): ``fit(w)`` -> mean, eigenvalues, eigenvectors, inliers."""

    def fit(w):
        cnt = np.bincount(seg, weights=w, minlength=M)
        mu = np.stack([np.bincount(seg, weights=w * pts[:, i], minlength=M) for i in range(3)], 1)
        mu /= np.maximum(cnt, 1.0)[:, None]
        d = pts - mu[seg]
        cov = np.empty((M, 3, 3))
        for i in range(3):
            for j in range(i, 3):
                cov[:, i, j] = cov[:, j, i] = np.bincount(seg, weights=w * d[:, i] * d[:, j], minlength=M)
        cov /= np.maximum(cnt - 1.0, 1.0)[:, None, None]  # np.cov's n - 1
        cov[cnt < 3] = np.eye(3)
        ev, evec = np.linalg.eigh(cov)
        inl = np.abs(((pts - mu[seg]) * evec[seg, :, 0]).sum(1)) < tol
        return mu, ev, evec, inl

    return fit
