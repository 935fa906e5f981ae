"""Rasterization of the Gaussian map: RGB, expected depth, alpha and top-k semantic maps.

    from embodiedsplat.render import render, render_view, RenderOutput
    out = render(means, quats, scales, opacities, colors, cam_to_world, intrinsics, W, H)

Backends: a numba tile rasterizer on CPU, a torch one on any device, ``gsplat`` on CUDA when
installed. See docs/rendering.md.
"""

from .api import BACKENDS, RenderError, RenderOutput, render, render_view
from .gsplat_backend import gsplat_available
from .projection import Projected, project, world_to_camera

__all__ = [
    "BACKENDS",
    "Projected",
    "RenderError",
    "RenderOutput",
    "gsplat_available",
    "project",
    "render",
    "render_view",
    "world_to_camera",
]
