"""Pairing of local with global Gaussians (broader fusion) and the confidence-weighted fusion rule."""

from __future__ import annotations

import torch

from .config import MapConfig
from .frame import Intrinsics
from .geometry import world_to_camera


def project_to_grid(
    means: torch.Tensor, cam_to_world: torch.Tensor, intrinsics: Intrinsics, grid: tuple[int, int], stride: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project world centres [M, 3] into the frame's strided pixel grid (h, w).

    Returns (gidx [V] int64 ids of the Gaussians in front of the camera that land on the grid,
    cell [V] int64 grid cell of each, z [V] float32 camera depth of each).
    """
    h, w = grid
    cam = world_to_camera(means, cam_to_world)
    z = cam[:, 2]
    zs = z.clamp_min(1e-6)
    u = intrinsics.fx * cam[:, 0] / zs + intrinsics.cx
    v = intrinsics.fy * cam[:, 1] / zs + intrinsics.cy
    off = stride // 2
    col = torch.round((u - off) / stride)
    row = torch.round((v - off) / stride)
    ok = (z > 1e-6) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    gidx = torch.nonzero(ok).squeeze(1)
    cell = (row[gidx] * w + col[gidx]).long()
    return gidx, cell, z[gidx]


def nearest_per_cell(gidx: torch.Tensor, cell: torch.Tensor, z: torch.Tensor, num_cells: int):
    """Z-buffer by scatter-reduce: per cell the minimum depth and the id of the Gaussian holding it.

    Returns (zmin [num_cells] float32, +inf where empty; owner [num_cells] int64, -1 where empty).
    Ties go to the largest id (deterministic).
    """
    zmin = torch.full((num_cells,), float("inf"), dtype=z.dtype, device=z.device)
    zmin.scatter_reduce_(0, cell, z, reduce="amin", include_self=True)
    owner = torch.full((num_cells,), -1, dtype=torch.int64, device=z.device)
    at_min = z == zmin[cell]
    owner.scatter_reduce_(0, cell[at_min], gidx[at_min], reduce="amax", include_self=True)
    return zmin, owner


def broader_fusion_pairs(
    local_depth: torch.Tensor, local_cell: torch.Tensor, zmin: torch.Tensor, owner: torch.Tensor, config: MapConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """The broader-fusion rule of FreeSplat++ (supp. A.2).

    Local i at cell c pairs with the nearest global m = owner[c] when
    ``-delta < d_l(i) - zmin[c] < upper`` with ``delta = max(ratio d_l, delta_min)`` and
    ``upper = max(ratio d_l, occluded_max)``; otherwise it is appended.

    Args:
        local_depth: [N] float32 d_l; local_cell: [N] int64 cells.
    Returns:
        (local_ids [P] int64, global_ids [P] int64) of the pairs.
    """
    m = owner[local_cell]
    diff = local_depth - zmin[local_cell]
    delta = torch.clamp_min(config.fuse_delta_ratio * local_depth, config.fuse_delta_min)
    upper = torch.clamp_min(config.fuse_occluded_ratio * local_depth, config.fuse_occluded_max)
    ok = (m >= 0) & (diff > -delta) & (diff < upper)
    local_ids = torch.nonzero(ok).squeeze(1)
    return local_ids, m[local_ids]


def weighted_mean(local: torch.Tensor, glob: torch.Tensor, wl: torch.Tensor, wg: torch.Tensor) -> torch.Tensor:
    """Eq. 2a for any attribute: (wl * local + wg * glob) / (wl + wg); local/glob [P, ...], w [P]."""
    shape = (-1,) + (1,) * (local.ndim - 1)
    wl, wg = wl.reshape(shape), wg.reshape(shape)
    return (wl * local + wg * glob) / (wl + wg)


def fuse_quaternions(ql: torch.Tensor, qg: torch.Tensor, wl: torch.Tensor, wg: torch.Tensor) -> torch.Tensor:
    """Confidence-weighted mean of unit quaternions [P, 4] (sign-aligned, renormalised)."""
    sign = torch.where((ql * qg).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    q = weighted_mean(ql * sign, qg, wl, wg)
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
