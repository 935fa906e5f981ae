"""Rendering real 7-Scenes maps back into the cameras that built them (needs the data sample)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from embodiedsplat.render import render, render_view

pytestmark = pytest.mark.data

W, H = 320, 240  # half resolution: quick on two cores


def psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    err = (a - b) ** 2
    mse = err[mask].mean() if mask is not None else err.mean()
    return float(-10 * torch.log10(mse))


def downscale(frame):
    """Frame colour [H, W, 3] float in [0, 1] and depth [H, W] at half resolution (pixel-centre aware)."""
    rgb = frame.rgb.permute(2, 0, 1)[None].float() / 255
    rgb = torch.nn.functional.interpolate(rgb, size=(H, W), mode="bilinear", antialias=True)[0].permute(1, 2, 0)
    return rgb, frame.depth[::2, ::2]  # sensor depth at (2i, 2j) ~ the centre of the half-res pixel


def pixel_splats(frame, stride: int = 2):
    """One isotropic Gaussian per `stride`-th valid depth pixel: a map built without the mapper."""
    K, d = frame.intrinsics, frame.depth[::stride, ::stride]
    v, u = torch.meshgrid(torch.arange(d.shape[0]) * stride, torch.arange(d.shape[1]) * stride, indexing="ij")
    ok = d > 0
    z = d[ok].double()
    pc = torch.stack([(u[ok] - K.cx) / K.fx * z, (v[ok] - K.cy) / K.fy * z, z], 1)
    means = (pc @ frame.pose[:3, :3].T + frame.pose[:3, 3]).float()
    M = means.shape[0]
    scales = (0.6 * stride * z / K.fx).float()[:, None].repeat(1, 3)
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(M, 1)
    colors = frame.rgb[::stride, ::stride][ok].float() / 255
    return means, quats, scales, torch.full((M,), 0.95), colors


@pytest.fixture(scope="module")
def frames(redkitchen_dir):
    from embodiedsplat.datasets import SevenScenesDataset

    ds = SevenScenesDataset(redkitchen_dir)
    return [ds[i] for i in range(0, 160, 10)]


def test_pixel_splats_reproduce_their_frame(frames, record_property):
    f = frames[0]
    out = render(*pixel_splats(f), f.pose, f.intrinsics.scaled(0.5), W, H)
    rgb, depth = downscale(f)
    valid = (depth > 0) & (out.alpha > 0.5)
    p = psnr(out.rgb, rgb, valid)
    rel = ((out.depth - depth).abs() / depth)[valid]
    record_property("psnr", p)
    record_property("depth_rel_median", float(rel.median()))
    assert valid.float().mean() > 0.7
    assert p > 25.0, p
    assert float(rel.median()) < 0.005
    # a pose off by a few centimetres renders a visibly different image
    moved = f.pose.clone()
    moved[:3, 3] += torch.tensor([0.05, 0.0, 0.0], dtype=moved.dtype)
    off = render(*pixel_splats(f), moved, f.intrinsics.scaled(0.5), W, H)
    assert psnr(off.rgb, rgb, valid & (off.alpha > 0.5)) < p - 5


def test_fused_map_reproduces_a_keyframe(frames, record_property):
    from embodiedsplat import MapConfig, OnlineMapper

    mapper = OnlineMapper(MapConfig())
    keys = [i for i, f in enumerate(frames) if mapper.add_frame(f).keyframe]
    assert len(keys) >= 5
    view = mapper.gaussians()
    f = frames[keys[len(keys) // 2]]
    out = render_view(view, f.pose, f.intrinsics.scaled(0.5), W, H)
    rgb, depth = downscale(f)
    valid = depth > 0
    p = psnr(out.rgb, rgb, valid)
    ratio = torch.maximum(out.depth / depth, depth / out.depth.clamp_min(1e-6))[valid]
    delta = float((ratio < 1.1).float().mean())
    abs_err = float((out.depth - depth).abs()[valid & (out.alpha > 0.5)].median())
    record_property("psnr", p)
    record_property("depth_delta_1_1", delta)
    record_property("depth_abs_median_m", abs_err)
    assert float((out.alpha > 0.5)[valid].float().mean()) > 0.9
    assert delta > 0.9, delta
    assert abs_err < 0.03, abs_err
    assert p > 15.0, p
    # the same map from another keyframe's pose is a worse match for this frame
    other = frames[keys[0]] if keys[0] != keys[len(keys) // 2] else frames[keys[-1]]
    wrong = render_view(view, other.pose, f.intrinsics.scaled(0.5), W, H)
    assert psnr(wrong.rgb, rgb, valid) < p - 1.0
    # a semantic map over the same view: one value per Gaussian, top-5 per pixel
    scores = view.means[:, 2].clone()  # any per-Gaussian scalar: world height
    sem = render_view(view, f.pose, f.intrinsics.scaled(0.5), W, H, gaussian_values=scores)
    assert sem.values.shape == (H, W, 1) and np.isfinite(sem.values.numpy()).all()
    covered = sem.topk_ids[..., 0] >= 0
    hm = sem.heatmap[covered]  # convex combinations of per-Gaussian scores
    assert float(hm.min()) >= float(scores.min()) - 1e-4 and float(hm.max()) <= float(scores.max()) + 1e-4
    assert (sem.heatmap[~covered] == 0).all()
