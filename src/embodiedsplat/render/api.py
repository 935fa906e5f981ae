"""Public entry points: :func:`render` and :func:`render_view`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..backends import BACKENDS as ENGINE_BACKENDS
from ..errors import ConfigError, RenderError
from ..frame import Intrinsics, check_pose
from .cpu import project_cpu, rasterize_cpu, scan_cpu
from .gsplat_backend import gsplat_available, rasterize_gsplat
from .projection import project, world_to_camera
from .torch_raster import rasterize_torch

BACKENDS = (*ENGINE_BACKENDS, "gsplat")
"""The engine's backend vocabulary (:mod:`embodiedsplat.backends`) plus "gsplat" (CUDA rasterizer)."""
MAX_SIZE = 16384




@dataclass(frozen=True)
class RenderOutput:
    """Rendered view; all tensors on the Gaussians' device.

    Attributes:
        rgb: [H, W, 3] float32, composited over the background.
        depth: [H, W] float32 metres, expected camera z ``sum_i w_i z_i / alpha``; 0 where alpha = 0.
        alpha: [H, W] float32 accumulated opacity ``1 - T``.
        values: [H, W, C] float32 semantic map (supp. B.2) or None: the top-k Gaussians of each pixel by
            rendering weight ``w_i = T_i alpha_i``, weights renormalised to sum to 1, combining their
            ``gaussian_values``; 0 where no Gaussian contributes. C = 1 for [M] values.
        topk_ids: [H, W, k] int64 Gaussian indices by decreasing weight, -1 = none (None without values).
        topk_weights: [H, W, k] float32 raw rendering weights of ``topk_ids`` (None without values).
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    alpha: torch.Tensor
    values: torch.Tensor | None = None
    topk_ids: torch.Tensor | None = None
    topk_weights: torch.Tensor | None = None

    @property
    def heatmap(self) -> torch.Tensor | None:
        """[H, W] float32: ``values[..., 0]`` (the score map of one text query), or None."""
        return None if self.values is None else self.values[..., 0]

    @property
    def labels(self) -> torch.Tensor | None:
        """[H, W] int64 argmax of ``values`` over C (class probabilities -> label image); -1 where no
        Gaussian contributes or all C values are 0 (the top-k Gaussians carry no semantics); None
        without values."""
        if self.values is None:
            return None
        lab = self.values.argmax(dim=-1)
        known = (self.topk_ids[..., 0] >= 0) & (self.values != 0).any(dim=-1)
        return torch.where(known, lab, torch.full_like(lab, -1))


def _check_gaussians(means, quats, scales, opacities, colors) -> int:
    named = {"means": means, "quats": quats, "scales": scales, "opacities": opacities, "colors": colors}
    for name, t in named.items():
        if not isinstance(t, torch.Tensor):
            raise RenderError(name, f"got {type(t).__name__}, expected a torch.Tensor")
        if not t.is_floating_point():
            raise RenderError(name, f"got dtype {t.dtype}, expected a float tensor")
    if means.ndim != 2 or means.shape[1] != 3:
        raise RenderError("means", f"got shape {tuple(means.shape)}, expected (M, 3)")
    M = means.shape[0]
    for name, shape in (("quats", (M, 4)), ("scales", (M, 3)), ("opacities", (M,)), ("colors", (M, 3))):
        if tuple(named[name].shape) != shape:
            raise RenderError(name, f"got shape {tuple(named[name].shape)}, expected {shape} for M={M}")
    for name, t in named.items():
        if t.device != means.device:
            raise RenderError(name, f"is on {t.device}, expected the device of means ({means.device})")
    if M == 0:
        return M
    if means.device.type == "cpu":  # one fused numba pass: torch's small reductions are slow on CPU
        problem = scan_cpu(means, quats, scales, opacities, colors)
        if problem is not None:
            field, msg, row = problem
            raise RenderError(field, f"{msg} (first at row {row})")
        return M
    for name, t in named.items():
        if not bool(torch.isfinite(t).all()):
            raise RenderError(name, "contains NaN or inf")
    if bool((scales < 0).any()):
        raise RenderError("scales", "has entries that are negative, NaN or inf, expected linear std-devs >= 0")
    if bool(((opacities < 0) | (opacities > 1)).any()):
        raise RenderError("opacities", "has entries outside [0, 1] (or NaN), expected opacities, not logits")
    if bool((quats.norm(dim=-1) < 1e-8).any()):
        raise RenderError("quats", "has zero-norm rows, expected unit quaternions (w, x, y, z)")
    return M


def _check_camera(cam_to_world, intrinsics, width, height, near, far) -> torch.Tensor:
    if isinstance(cam_to_world, torch.Tensor):
        cam_to_world = cam_to_world.detach().cpu()
    pose = check_pose(cam_to_world, field="cam_to_world")  # FrameError on a bad pose
    if not isinstance(intrinsics, Intrinsics):
        raise RenderError("intrinsics", f"got {type(intrinsics).__name__}, expected embodiedsplat.Intrinsics")
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_SIZE:
            raise RenderError(name, f"got {v!r}, expected an int in [1, {MAX_SIZE}]")
    if not (isinstance(near, (int, float)) and math.isfinite(near) and near > 0):
        raise RenderError("near", f"got {near!r}, expected a finite number > 0")
    if not (isinstance(far, (int, float)) and math.isfinite(far) and far > near):
        raise RenderError("far", f"got {far!r}, expected a finite number > near ({near!r})")
    return pose


def _resolve_backend(backend: str, device: torch.device, want_topk: bool) -> str:
    if backend not in BACKENDS:
        raise ConfigError("backend", f"got {backend!r}, expected one of {BACKENDS}")
    if backend == "auto":
        if device.type == "cpu":
            return "numba"
        if device.type == "cuda" and not want_topk and gsplat_available():
            return "gsplat"
        return "torch"
    if backend == "gsplat":
        if want_topk:
            raise ConfigError("backend", "gsplat has no top-k weights; use 'torch' or 'auto' for gaussian_values")
        if device.type != "cuda" or not gsplat_available():
            raise ConfigError("backend", f"'gsplat' needs CUDA tensors and gsplat installed (device {device})")
    return backend


def render(
    means: torch.Tensor,  # [M, 3] float32 world
    quats: torch.Tensor,  # [M, 4] float32 unit w, x, y, z (local-to-world)
    scales: torch.Tensor,  # [M, 3] float32 linear std-devs
    opacities: torch.Tensor,  # [M] float32 in (0, 1)
    colors: torch.Tensor,  # [M, 3] float32 RGB in [0, 1]
    cam_to_world,  # [4, 4] camera-to-world, OpenCV axes
    intrinsics: Intrinsics,
    width: int,
    height: int,
    background=(0.0, 0.0, 0.0),
    gaussian_values: torch.Tensor | None = None,  # [M] or [M, C] float
    topk: int = 5,
    near: float = 0.01,
    far: float = 100.0,
    backend: str = "auto",
) -> RenderOutput:
    """Render colour, expected depth, alpha and (optionally) a top-k semantic map of 3D Gaussians.

    3DGS forward pass: EWA projection with a 0.3 px low-pass dilation, a 3-sigma footprint,
    16x16 tiles, per-tile depth sort and front-to-back compositing (alpha clamp 0.99, skip
    alpha < 1/255, stop before T < 1e-4). See docs/rendering.md.

    Args:
        background: RGB triple (or [3] tensor) composited where the Gaussians leave transmittance.
        gaussian_values: per-Gaussian scores ([M], e.g. a text query's similarities) or class
            probabilities ([M, C]); when given, ``values``/``labels``/``topk_*`` are filled.
        topk: number of Gaussians per pixel kept for ``values`` (supp. B.2 uses 5).
        near, far: Gaussians whose camera z is outside (near, far) are culled.
        backend: "auto" (CPU: "numba"; CUDA: "gsplat" if installed and no values, else "torch"),
            "numba" (CPU), "torch" (any device) or "gsplat" (CUDA, no values).

    Raises:
        RenderError / FrameError / ConfigError on malformed inputs (the message names the field).
    """
    M = _check_gaussians(means, quats, scales, opacities, colors)
    pose = _check_camera(cam_to_world, intrinsics, width, height, near, far)
    dev = means.device
    if gaussian_values is not None:
        if not isinstance(gaussian_values, torch.Tensor) or not gaussian_values.is_floating_point():
            raise RenderError("gaussian_values", "expected a float torch.Tensor of shape (M,) or (M, C)")
        if gaussian_values.ndim not in (1, 2) or gaussian_values.shape[0] != M:
            raise RenderError(
                "gaussian_values", f"got shape {tuple(gaussian_values.shape)}, expected ({M},) or ({M}, C)"
            )
        if isinstance(topk, bool) or not isinstance(topk, int) or not 1 <= topk <= 64:
            raise RenderError("topk", f"got {topk!r}, expected an int in [1, 64]")
    bg = torch.as_tensor(background, dtype=torch.float32).to(dev).reshape(-1)
    if bg.shape != (3,) or not bool(torch.isfinite(bg).all()):
        raise RenderError("background", f"got {background!r}, expected 3 finite floats")
    want_topk = gaussian_values is not None
    which = _resolve_backend(backend, dev, want_topk)
    if which == "numba" and dev.type != "cpu":
        raise ConfigError("backend", f"'numba' runs on CPU tensors, got device {dev}")

    viewmat = world_to_camera(pose)  # [4, 4] float64 CPU
    k = topk if want_topk else 0
    if which == "gsplat":
        rgb, depth, alpha = rasterize_gsplat(
            means, quats, scales, opacities, colors, viewmat, intrinsics, width, height, near, far
        )
        return RenderOutput(rgb + (1.0 - alpha)[..., None] * bg, depth, alpha)

    values = None
    if which == "numba":
        proj = project_cpu(means, quats, scales, opacities, colors, viewmat, intrinsics, width, height, near, far)
        vals = None if not want_topk else (gaussian_values[:, None] if gaussian_values.ndim == 1 else gaussian_values)
        rgb, dsum, alpha, ids, w, values = rasterize_cpu(proj, opacities, colors, width, height, topk=k, values=vals)
    else:
        cdt = torch.float64 if means.dtype == torch.float64 else torch.float32
        proj = project(means.to(cdt), quats, scales, opacities, viewmat, intrinsics, width, height, near, far)
        rgb, dsum, alpha, ids, w = rasterize_torch(proj, opacities, colors, width, height, topk=k)
    rgb, dsum, alpha = rgb.to(dev), dsum.to(dev), alpha.to(dev)
    depth = torch.where(alpha > 0, dsum / alpha.clamp_min(1e-12), torch.zeros_like(dsum))
    out_rgb = rgb + (1.0 - alpha)[..., None] * bg
    if not want_topk:
        return RenderOutput(out_rgb, depth, alpha)
    ids, w = ids.to(dev).long(), w.to(dev)
    if values is not None:  # the numba rasterizer combined the top-k values itself
        return RenderOutput(out_rgb, depth, alpha, values, ids, w)
    wn = w / w.sum(-1, keepdim=True).clamp_min(1e-12)  # renormalised top-k weights
    vals = gaussian_values.to(dev, torch.float32)
    vals = vals[:, None] if vals.ndim == 1 else vals  # [M, C]
    # one top-k rank at a time: [H, W, C] temporaries, never the [H, W, k, C] gather (k times the memory:
    # 1024 classes at 256 x 256 with k = 5 were 1.3 GB each for the gather and the weighted product)
    values = torch.zeros((*ids.shape[:2], vals.shape[1]), dtype=torch.float32, device=dev)  # [H, W, C]
    for j in range(ids.shape[-1]):
        idj = ids[..., j]                                                   # [H, W]
        values.addcmul_(vals[idj.clamp_min(0)], (wn[..., j] * (idj >= 0))[..., None])
    return RenderOutput(out_rgb, depth, alpha, values, ids, w)


def render_view(view, cam_to_world, intrinsics: Intrinsics, width: int, height: int, **kw) -> RenderOutput:
    """:func:`render` for any object with ``means, quats, scales, opacities, colors`` (a GaussianView)."""
    for name in ("means", "quats", "scales", "opacities", "colors"):
        if not hasattr(view, name):
            raise RenderError("view", f"{type(view).__name__} has no attribute {name!r}")
    return render(
        view.means, view.quats, view.scales, view.opacities, view.colors,
        cam_to_world, intrinsics, width, height, **kw,
    )
