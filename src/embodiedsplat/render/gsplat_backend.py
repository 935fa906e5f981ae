"""Optional CUDA backend: ``gsplat.rasterization`` behind the same contract (RGB, depth, alpha).

gsplat puts pixel centres at ``+0.5`` (it samples pixel ``(i, j)`` at ``(j + 0.5, i + 0.5)``), so the
principal point is shifted by half a pixel to keep the OpenCV convention of the torch path. gsplat
clamps alpha at 0.999 (3DGS: 0.99) and uses a square 3-sigma box per Gaussian instead of the
ellipse rule of :mod:`~embodiedsplat.render.projection`; outputs agree within a small tolerance.
"""

from __future__ import annotations

import torch

from ..frame import Intrinsics


def gsplat_available() -> bool:
    """True when gsplat imports and CUDA is usable."""
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:  # pragma: no cover - depends on the environment
        return False
    return True


def rasterize_gsplat(
    means: torch.Tensor,  # [M, 3] float32 (CUDA)
    quats: torch.Tensor,  # [M, 4] float32 w, x, y, z
    scales: torch.Tensor,  # [M, 3] float32
    opacities: torch.Tensor,  # [M] float32
    colors: torch.Tensor,  # [M, 3] float32
    viewmat: torch.Tensor,  # [4, 4] world-to-camera
    intrinsics: Intrinsics,
    width: int,
    height: int,
    near: float,
    far: float,
    tile: int = 16,
):
    """-> (rgb [H, W, 3] without background, expected depth [H, W] (0 where alpha = 0), alpha [H, W])."""
    from gsplat import rasterization  # optional dependency

    dev = means.device
    K = torch.tensor(
        [[intrinsics.fx, 0.0, intrinsics.cx + 0.5], [0.0, intrinsics.fy, intrinsics.cy + 0.5], [0.0, 0.0, 1.0]],
        dtype=torch.float32, device=dev,
    )
    out, alphas, _ = rasterization(
        means.float(), quats.float(), scales.float(), opacities.float(), colors.float(),
        viewmat.to(dev, torch.float32)[None], K[None], width, height,
        near_plane=near, far_plane=far, eps2d=0.3, tile_size=tile, render_mode="RGB+ED",
        rasterize_mode="classic",
    )
    alpha = alphas[0, ..., 0]
    depth = torch.where(alpha > 0, out[0, ..., 3], torch.zeros_like(alpha))
    return out[0, ..., :3], depth, alpha
