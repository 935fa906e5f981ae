"""EWA projection of 3D Gaussians onto the image plane (3DGS eq. 1, Zwicker et al. 2002).

Shared by every CPU/torch backend, so the footprint rule is defined once:

* ``Sigma_2D = J W Sigma W^T J^T + eps2d * I`` (the low-pass dilation of 3DGS, ``eps2d = 0.3`` px);
  ``J`` is the perspective Jacobian at the camera-space mean, with ``x/z`` and ``y/z`` clamped to
  1.3x the field of view as in 3DGS / gsplat.
* A Gaussian touches pixel ``p`` iff ``d^T Sigma_2D^{-1} d <= r2`` with ``d = p - mu_2D`` and
  ``r2 = min(9, 2 ln(255 o))``: its 3-sigma ellipse, shrunk to where ``o exp(-d^2/2) >= 1/255``
  (3DGS skips alpha < 1/255 anyway). The rule depends on the pixel and the Gaussian only, never on
  the tiling, so tiles are a pure acceleration and a brute-force reference can reproduce it.
* ``bbox`` is the pixel bounding box of that ellipse (``|dx| <= sqrt(r2 Sigma_xx)``), clipped to
  the image; an empty box (``x0 > x1``) marks a culled Gaussian (behind ``near``, beyond ``far``,
  off screen, degenerate, or opacity < 1/255).

Pixel centres sit at integer coordinates (OpenCV), so ``mu_2D = (fx x/z + cx, fy y/z + cy)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..frame import Intrinsics
from ..geometry import matrix_from_quaternion

ALPHA_MIN = 1.0 / 255.0
"""Contributions below this alpha are skipped (3DGS)."""
ALPHA_MAX = 0.99
"""Per-Gaussian alpha clamp (3DGS)."""
T_MIN = 1e-4
"""Compositing stops before transmittance would fall below this (3DGS early termination)."""
SIGMA_CUTOFF2 = 9.0
"""Squared Mahalanobis radius of the footprint (3 sigma)."""


@dataclass(frozen=True)
class Projected:
    """Screen-space Gaussians, one row per input Gaussian (culled ones have an empty ``rect``)."""

    xy: torch.Tensor  # [M, 2] float32 pixel centre mu_2D
    conic: torch.Tensor  # [M, 3] float32 (a, b, c) of Sigma_2D^{-1} = [[a, b], [b, c]]
    depth: torch.Tensor  # [M] float32 camera z of the mean
    r2: torch.Tensor  # [M] float32 squared Mahalanobis cut-off of the footprint
    bbox: torch.Tensor  # [M, 4] int32 pixel box (x0, y0, x1, y1), inclusive, clipped; empty: x0 > x1
    packed: torch.Tensor | None = None  # [M, 16] float32 CPU record (numba path, see render.cpu.REC)
    sort_key: np.ndarray | None = None  # [M] uint32 numpy: float32 bits of depth, 0xFFFFFFFF culled (numba path)

    @property
    def visible(self) -> torch.Tensor:  # [M] bool
        return self.bbox[:, 0] <= self.bbox[:, 2]

    def rect(self, tile: int = 16) -> torch.Tensor:
        """[M, 4] int32 inclusive tile box (empty boxes stay empty: -1 // tile = -1)."""
        return torch.div(self.bbox, tile, rounding_mode="floor")


def world_to_camera(cam_to_world: torch.Tensor) -> torch.Tensor:
    """[4, 4] rigid camera-to-world -> its inverse (exact for rigid transforms)."""
    R = cam_to_world[:3, :3]
    t = cam_to_world[:3, 3]
    out = torch.eye(4, dtype=cam_to_world.dtype, device=cam_to_world.device)
    out[:3, :3] = R.T
    out[:3, 3] = -(R.T @ t)
    return out


def project(
    means: torch.Tensor,  # [M, 3] float world
    quats: torch.Tensor,  # [M, 4] float w, x, y, z
    scales: torch.Tensor,  # [M, 3] float linear std-devs
    opacities: torch.Tensor,  # [M] float in (0, 1)
    viewmat: torch.Tensor,  # [4, 4] world-to-camera
    intrinsics: Intrinsics,
    width: int,
    height: int,
    near: float = 0.01,
    far: float = 100.0,
    eps2d: float = 0.3,
) -> Projected:
    """Project Gaussians; computes in the dtype of ``means`` and returns float32 screen quantities."""
    dt = means.dtype
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    V = viewmat.to(device=means.device, dtype=dt)
    W = V[:3, :3]  # [3, 3]
    p = means @ W.T + V[:3, 3]  # [M, 3] camera space
    x, y, z = p.unbind(-1)
    in_range = (z > near) & (z < far)
    zs = torch.where(in_range, z, torch.ones_like(z))  # safe divisor for culled rows

    # Perspective Jacobian with 3DGS/gsplat clamping of x/z, y/z to 1.3x the field of view.
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    u = (x / zs).clamp(-(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    v = (y / zs).clamp(-(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    zero = torch.zeros_like(zs)
    J = torch.stack(
        [fx / zs, zero, -fx * u / zs, zero, fy / zs, -fy * v / zs], dim=-1
    ).reshape(-1, 2, 3)  # [M, 2, 3]

    # Sigma_2D = (J W R S)(J W R S)^T
    A = (J @ W) @ matrix_from_quaternion(quats.to(dt))  # [M, 2, 3]
    A = A * scales.to(dt)[:, None, :]
    cov = A @ A.transpose(1, 2)  # [M, 2, 2]
    a = cov[:, 0, 0] + eps2d
    b = cov[:, 0, 1]
    c = cov[:, 1, 1] + eps2d
    det = a * c - b * b
    ok = in_range & (det > 0) & torch.isfinite(det)
    inv_det = 1.0 / torch.where(ok, det, torch.ones_like(det))
    conic = torch.stack([c * inv_det, -b * inv_det, a * inv_det], dim=-1)

    mx = fx * x / zs + cx
    my = fy * y / zs + cy
    op = opacities.to(dt)
    r2 = torch.clamp(2.0 * torch.log((255.0 * op).clamp_min(1e-30)), max=SIGMA_CUTOFF2)
    ok = ok & (r2 > 0)
    r2 = torch.where(ok, r2, torch.zeros_like(r2))
    # Bounding box of the ellipse d^T Sigma^-1 d <= r2, with a hair of margin for float rounding.
    ex = torch.sqrt(r2 * a.clamp_min(0)) * (1 + 1e-4) + 1e-3
    ey = torch.sqrt(r2 * c.clamp_min(0)) * (1 + 1e-4) + 1e-3
    big = float(4 * max(width, height) + 16)
    px0 = torch.ceil(mx - ex).clamp(-big, big)
    px1 = torch.floor(mx + ex).clamp(-big, big)
    py0 = torch.ceil(my - ey).clamp(-big, big)
    py1 = torch.floor(my + ey).clamp(-big, big)
    ok = ok & torch.isfinite(mx) & torch.isfinite(my)
    ok = ok & (px1 >= 0) & (px0 <= width - 1) & (py1 >= 0) & (py0 <= height - 1) & (px0 <= px1) & (py0 <= py1)
    bbox = torch.stack(
        [px0.clamp(0, width - 1), py0.clamp(0, height - 1), px1.clamp(0, width - 1), py1.clamp(0, height - 1)],
        dim=-1,
    ).to(torch.int32)
    empty = torch.tensor([0, 0, -1, -1], dtype=torch.int32, device=bbox.device)
    bbox = torch.where(ok[:, None], bbox, empty)
    f32 = torch.float32
    return Projected(
        xy=torch.stack([mx, my], dim=-1).to(f32),
        conic=conic.to(f32),
        depth=torch.where(ok, z, zero).to(f32),
        r2=r2.to(f32),
        bbox=bbox,
    )


def num_tiles(width: int, height: int, tile: int = 16) -> tuple[int, int]:
    """(tiles_x, tiles_y) covering a width x height image."""
    return math.ceil(width / tile), math.ceil(height / tile)
