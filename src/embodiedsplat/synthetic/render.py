"""Vectorised ray casting of a :class:`~.scene.Scene` (oriented boxes) into RGB-D and label images.

One ray per pixel (OpenCV pinhole, camera-to-world pose), slab test against every box at once.
Everything is batched torch on the CPU (or any device); no Python loop over pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..frame import Intrinsics
from .scene import CHECKER, NOISE, STRIPES, Scene


@dataclass
class Render:
    """Noise-free render of one view.

    Attributes:
        depth: [H, W] float32 z-depth in metres (0 where no box is hit).
        box: [H, W] int64 index of the box hit (-1 none).
        normal: [H, W, 3] float32 world normal of the surface hit.
        points: [H, W, 3] float32 world hit points.
        rgb: [H, W, 3] float32 shaded colour in [0, 1].
    """

    depth: torch.Tensor
    box: torch.Tensor
    normal: torch.Tensor
    points: torch.Tensor
    rgb: torch.Tensor


def _hash_noise(p: torch.Tensor, freq: torch.Tensor) -> torch.Tensor:
    """Smooth-ish value noise in [0, 1] of [N, 3] points at per-point frequency [N] (sum of sines)."""
    q = p * freq[:, None]
    n = (torch.sin(q[:, 0] * 1.7 + q[:, 1] * 3.1) * torch.sin(q[:, 1] * 2.3 - q[:, 2] * 1.3)
         + 0.5 * torch.sin(q[:, 2] * 4.7 + q[:, 0] * 2.9) + 0.25 * torch.sin(7.3 * q.sum(1)))
    return (n / 1.75 + 1) / 2


def render_view(scene: Scene, pose: np.ndarray, K: Intrinsics, width: int, height: int,
                light: tuple[float, float, float] = (0.3, 0.5, 1.0), chunk: int = 32768) -> Render:
    """Ray-cast ``scene`` from camera-to-world ``pose`` [4, 4]."""
    dt = torch.float64
    pose_t = torch.as_tensor(pose, dtype=dt)
    v, u = torch.meshgrid(torch.arange(height, dtype=dt), torch.arange(width, dtype=dt), indexing="ij")
    d_cam = torch.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, torch.ones_like(u)], -1).reshape(-1, 3)
    d_world = d_cam @ pose_t[:3, :3].T  # [N, 3], z-component in camera = 1 so t = z-depth
    origin = pose_t[:3, 3]
    c = torch.as_tensor(scene.centers, dtype=dt)
    h = torch.as_tensor(scene.halves, dtype=dt)
    yaw = torch.as_tensor(scene.yaws, dtype=dt)
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    # world -> local rotation per box: R^T with R = Rz(yaw)
    Rt = torch.zeros(len(yaw), 3, 3, dtype=dt)
    Rt[:, 0, 0], Rt[:, 0, 1], Rt[:, 1, 0], Rt[:, 1, 1], Rt[:, 2, 2] = cy, sy, -sy, cy, 1.0
    # frustum culling: drop boxes whose 8 corners all lie outside one side of the view frustum
    signs = torch.tensor([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=dt)
    corners = c[:, None] + torch.einsum("bji,bkj->bki", Rt, signs[None] * h[:, None])  # [B, 8, 3] (R = Rt^T)
    cam = (corners - origin) @ pose_t[:3, :3]  # world -> camera: R_c2w^T (p - o)
    x, y, z = cam.unbind(-1)
    u0, u1 = (-0.5 - K.cx) / K.fx, (width - 0.5 - K.cx) / K.fx
    v0, v1 = (-0.5 - K.cy) / K.fy, (height - 0.5 - K.cy) / K.fy
    outside = ((z <= 1e-4).all(1) | (x < u0 * z).all(1) | (x > u1 * z).all(1)
               | (y < v0 * z).all(1) | (y > v1 * z).all(1))
    keep = torch.nonzero(~outside)[:, 0]
    if keep.numel() == 0:
        keep = torch.zeros(1, dtype=torch.int64)
    c_all = c
    c, h, Rt_all, Rt = c[keep], h[keep], Rt, Rt[keep]
    o_l = torch.einsum("bij,bj->bi", Rt, origin[None] - c)  # [B, 3]
    N = d_world.shape[0]
    t_best = torch.full((N,), float("inf"), dtype=dt)
    b_best = torch.full((N,), -1, dtype=torch.int64)
    ax_best = torch.zeros(N, dtype=torch.int64)
    f32 = torch.float32
    Rt32, h32, o32 = Rt.to(f32), h.to(f32)[None], o_l.to(f32)[None]
    for s in range(0, N, chunk):
        d = d_world[s:s + chunk].to(f32)
        d_l = torch.einsum("bij,nj->nbi", Rt32, d)  # [n, B, 3]
        inv = 1.0 / (d_l + (d_l == 0).to(f32) * 1e-12)
        t1 = (-h32 - o32) * inv
        t2 = (h32 - o32) * inv
        t_in, axis = torch.minimum(t1, t2).max(-1)  # [n, B] entry distance and its axis
        t_out = torch.maximum(t1, t2).amin(-1)
        t_in = t_in.masked_fill((t_out < t_in) | (t_in <= 1e-4), float("inf"))
        tb, bb = t_in.min(-1)
        t_best[s:s + chunk] = tb.to(dt)
        b_best[s:s + chunk] = bb.masked_fill(~torch.isfinite(tb), -1)
        ax_best[s:s + chunk] = axis.gather(1, bb[:, None])[:, 0]
    b_best = torch.where(b_best >= 0, keep[b_best.clamp(min=0)], b_best)  # back to scene box ids
    c, Rt = c_all, Rt_all
    hit = b_best >= 0
    bi = b_best.clamp(min=0)
    t = torch.where(hit, t_best, torch.zeros_like(t_best))
    pts = origin[None] + t[:, None] * d_world  # [N, 3]
    # normal: the entry face axis, against the local ray direction, rotated back to world
    d_l = torch.einsum("nij,nj->ni", Rt[bi], d_world)
    n_l = torch.zeros_like(d_l)
    n_l.scatter_(1, ax_best[:, None], -torch.sign(d_l.gather(1, ax_best[:, None])))
    normal = torch.einsum("nji,nj->ni", Rt[bi], n_l)  # R = Rt^T
    # texture in box-local coordinates
    p_l = torch.einsum("nij,nj->ni", Rt[bi], pts - c[bi])
    albedo = torch.as_tensor(scene.albedo, dtype=dt)[bi]
    pattern = torch.as_tensor(scene.pattern)[bi]
    freq = torch.as_tensor(scene.freq, dtype=dt)[bi]
    stripes = 0.85 + 0.15 * torch.sin(p_l[:, 0] * freq * 6.0 + 2 * torch.sin(p_l[:, 1] * 3.0))
    checker = 0.8 + 0.2 * ((torch.floor(p_l[:, 0] * freq) + torch.floor(p_l[:, 1] * freq)) % 2)
    noise = 0.8 + 0.3 * _hash_noise(p_l, freq)
    tex = torch.ones_like(t)
    tex = torch.where(pattern == STRIPES, stripes, tex)
    tex = torch.where(pattern == CHECKER, checker, tex)
    tex = torch.where(pattern == NOISE, noise, tex)
    L = torch.tensor(light, dtype=dt)
    L = L / L.norm()
    lambert = (normal @ L).clamp(min=0)
    shade = 0.45 + 0.55 * lambert - 0.03 * (t - 2).clamp(min=0)
    rgb = (albedo * (tex * shade)[:, None]).clamp(0, 1)
    rgb = torch.where(hit[:, None], rgb, torch.zeros_like(rgb))
    return Render(
        depth=t.reshape(height, width).float(),
        box=b_best.reshape(height, width),
        normal=normal.reshape(height, width, 3).float(),
        points=pts.reshape(height, width, 3).float(),
        rgb=rgb.reshape(height, width, 3).float(),
    )
