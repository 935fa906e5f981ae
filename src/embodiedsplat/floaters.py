"""Post refinement: FreeSplat++-style weighted floater removal (supp. A.2 "Post Refinement").

The mapper keeps a :class:`KeyframeDepth` per keyframe (its strided depth and pose); after the
stream, :func:`remove_floaters` lowers the opacity of Gaussians that float in front of the surfaces
those views saw.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .config import MapConfig
from .frame import Frame, Intrinsics
from .fusion import project_to_grid
from .gaussians import strided_grid


@dataclass
class KeyframeDepth:
    """A keyframe kept for floater removal: strided depth, pose, grid intrinsics."""

    depth: torch.Tensor  # [h, w] float16 metres (0 = no depth)
    pose: torch.Tensor  # [4, 4] float64 camera-to-world
    intrinsics: Intrinsics  # of the strided grid


def keyframe_depth(frame: Frame, local, stride: int, sensed: torch.Tensor | None = None,
                   depth_min: float = 0.0) -> KeyframeDepth:
    """The strided depth grid of a keyframe from its local Gaussians (cells without one hold 0).
    ``sensed`` ([H, W] float32, or None): the depth before a fill of its holes; cells without a sensed
    value above ``depth_min`` there hold 0 too (filled depth is no evidence for floater removal)."""
    h, w = local.grid
    grid = torch.zeros(h * w, dtype=torch.float16, device=local.depth.device)
    grid[local.cell] = local.depth.to(torch.float16)
    if sensed is not None:
        rows, cols = strided_grid(frame.height, frame.width, stride)
        s = sensed[rows][:, cols].reshape(-1).to(grid.device)
        grid[~(torch.isfinite(s) & (s > depth_min))] = 0
    K, off = frame.intrinsics, stride // 2
    return KeyframeDepth(
        grid.reshape(h, w), frame.pose.clone(),
        Intrinsics(K.fx / stride, K.fy / stride, (K.cx - off) / stride, (K.cy - off) / stride),
    )


def floater_ratio(means: torch.Tensor, views: list[KeyframeDepth], config: MapConfig) -> torch.Tensor:
    """[M] float32: the fraction of the views that see a Gaussian (``means`` [M, 3]) in which it is a floater.

    A Gaussian that projects onto a cell with valid depth D and sits more than
    ``max(floater_margin_ratio * D, floater_margin_min)`` in front of it is a floater in that view.
    """
    M = means.shape[0]
    seen = torch.zeros(M, dtype=torch.float32, device=means.device)
    front = torch.zeros(M, dtype=torch.float32, device=means.device)
    for view in views:  # a loop over views, vectorised over Gaussians
        h, w = view.depth.shape
        gidx, cell, z = project_to_grid(means, view.pose, view.intrinsics, (h, w), 1)
        D = view.depth.reshape(-1)[cell].float()
        ok = D > config.depth_min
        gidx, z, D = gidx[ok], z[ok], D[ok]
        margin = torch.clamp_min(config.floater_margin_ratio * D, config.floater_margin_min)
        seen.index_add_(0, gidx, torch.ones_like(z))
        front.index_add_(0, gidx, (z < D - margin).float())
    return torch.where(seen > 0, front / seen.clamp_min(1), torch.zeros_like(seen))


def remove_floaters(means: torch.Tensor, opacities: torch.Tensor, views: list[KeyframeDepth], config: MapConfig) -> int:
    """Scale ``opacities`` [M] in place by ``1 - floater_ratio``; returns how many were lowered."""
    if means.shape[0] == 0 or not views:
        return 0
    ratio = floater_ratio(means, views, config)
    opacities.mul_(1.0 - ratio)
    return int((ratio > 0).sum())
