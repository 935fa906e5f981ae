"""Rendering: CPU frames per second at 512x384, and novel-view quality of a fused 7-Scenes map.

Speed (``fps_100k``, ``fps_1m``, ``ms_1m``; ``heatmap_ms_1m``: the same 1M scene with per-pixel top-5
values of a per-Gaussian score, as a query heatmap renders): whole-scene maps of pixel splats (one isotropic Gaussian per
2nd depth pixel of frames spread over the trajectory, randomly cut to exactly N Gaussians),
rendered from held-out poses; only ``render`` is timed (input checks included); ``cpu_ms_*`` /
``heatmap_cpu_ms_1m``: the process CPU time of the same calls (all threads). ``fps_1m_in_view``
takes the 1M Gaussians from the frames nearest the view instead (almost all of them visible).

Quality: OnlineMapper fuses every ``--feed``-th frame; the evaluation frames sit halfway between fed
frames, so none of them is a keyframe. PSNR and SSIM against the colour image, depth accuracy
delta < 1.1 (max(d/d*, d*/d) < 1.1 over valid sensor depth, an empty pixel counts as a miss).

Usage: ``python bench/render.py [--json PATH] [--feed 10] [--eval 10] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_json_argument, machine_info, print_table, time_ms, write_json  # noqa: E402

from embodiedsplat import MapConfig, OnlineMapper  # noqa: E402
from embodiedsplat.datasets import SevenScenesDataset, default_data_root  # noqa: E402
from embodiedsplat.render import render, render_view  # noqa: E402

W, H = 512, 384


def pixel_splats(frames, stride: int = 2):
    """[M] isotropic Gaussians, one per `stride`-th valid depth pixel of each frame (world space)."""
    out = []
    for f in frames:
        K, d = f.intrinsics, f.depth[::stride, ::stride]
        v, u = torch.meshgrid(torch.arange(d.shape[0]) * stride, torch.arange(d.shape[1]) * stride, indexing="ij")
        ok = d > 0
        z = d[ok].double()
        pc = torch.stack([(u[ok] - K.cx) / K.fx * z, (v[ok] - K.cy) / K.fy * z, z], 1)
        means = (pc @ f.pose[:3, :3].T + f.pose[:3, 3]).float()
        scales = (0.6 * stride * z / K.fx).float()[:, None].repeat(1, 3)
        out.append((means, scales, f.rgb[::stride, ::stride][ok].float() / 255))
    means, scales, colors = (torch.cat(x) for x in zip(*out, strict=True))
    M = means.shape[0]
    quats = torch.zeros(M, 4)
    quats[:, 0] = 1
    return means, quats, scales, torch.full((M,), 0.9), colors


def subsample(g, n: int, seed: int = 0):
    M = g[0].shape[0]
    if M < n:
        raise SystemExit(f"only {M} splats, need {n}: use more frames")
    keep = torch.randperm(M, generator=torch.Generator().manual_seed(seed))[:n]
    return tuple(t[keep].contiguous() for t in g)


def ground_truth(frame):
    rgb = frame.rgb.permute(2, 0, 1)[None].float() / 255
    rgb = torch.nn.functional.interpolate(rgb, size=(H, W), mode="bilinear", antialias=True)[0].permute(1, 2, 0)
    depth = np.asarray(Image.fromarray(frame.depth.numpy()).resize((W, H), Image.NEAREST))
    return rgb, torch.from_numpy(depth.copy())


def ssim(a: torch.Tensor, b: torch.Tensor) -> float:
    from skimage.metrics import structural_similarity

    return float(structural_similarity(a.numpy(), b.numpy(), channel_axis=2, data_range=1.0))


def quality(out, frame) -> dict:
    rgb, depth = ground_truth(frame)
    pred = out.rgb.clamp(0, 1)
    valid = depth > 0
    ratio = torch.maximum(out.depth / depth.clamp_min(1e-6), depth / out.depth.clamp_min(1e-6))[valid]
    return {
        "psnr": float(-10 * torch.log10(((pred - rgb) ** 2).mean())),
        "ssim": ssim(pred, rgb),
        "depth_delta_1_1": float((ratio < 1.1).float().mean()),
        "depth_abs_rel": float(((out.depth - depth).abs() / depth)[valid & (out.depth > 0)].mean()),
        "coverage": float((out.alpha > 0.5).float().mean()),
    }


def speed(ds, K, held: list[int], backend: str, repeats: int, res: dict) -> list:
    """Timing of whole-scene and in-view splat maps; fills ``res``, returns table rows."""
    n = len(ds)
    scene = pixel_splats([ds[int(i)] for i in np.linspace(0, n - 1, 16).round()])
    views = [ds[held[j]] for j in (0, len(held) // 2, len(held) - 1)]
    rows = []
    for name, num in (("100k", 100_000), ("1m", 1_000_000)):
        g = subsample(scene, num)
        t = [time_ms(lambda g=g, v=v: render(*g, v.pose, K, W, H, backend=backend), repeats) for v in views]
        ms = float(np.median([x["median_ms"] for x in t]))
        res[f"fps_{name}"], res[f"ms_{name}"] = 1e3 / ms, ms
        res[f"cpu_ms_{name}"] = float(np.median([x["cpu_median_ms"] for x in t]))  # all threads
        rows.append((f"{name} whole scene", num, ms, 1e3 / ms))
        if name == "1m":  # the heatmap of a query: per-pixel top-5 values of a per-Gaussian score
            t = [time_ms(lambda g=g, v=v: render(*g, v.pose, K, W, H, gaussian_values=g[4][:, 0].contiguous(),
                                                 backend=backend), repeats) for v in views]
            hm = float(np.median([x["median_ms"] for x in t]))
            res["heatmap_ms_1m"] = hm
            res["heatmap_cpu_ms_1m"] = float(np.median([x["cpu_median_ms"] for x in t]))
            rows.append(("1m whole scene + top-5 values (heatmap)", num, hm, 1e3 / hm))
    v = views[1]
    near = np.argsort([float((ds[i].pose[:3, 3] - v.pose[:3, 3]).norm()) for i in range(0, n, 10)])[:16]
    dense = subsample(pixel_splats([ds[int(i) * 10] for i in near]), 1_000_000)
    for name, extra in (("1m_in_view", {}), ("1m_in_view_topk", {"gaussian_values": dense[4]})):
        t = time_ms(lambda extra=extra: render(*dense, v.pose, K, W, H, backend=backend, **extra), repeats)
        res[f"fps_{name}"] = 1e3 / t["median_ms"]
        rows.append((name.replace("_", " ").replace("topk", "+ top-5 values"), 1_000_000, t["median_ms"],
                     1e3 / t["median_ms"]))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data_root() / "7scenes-redkitchen")
    ap.add_argument("--feed", type=int, default=10, help="the mapper gets every N-th frame")
    ap.add_argument("--eval", type=int, default=10, help="number of held-out frames to score")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--backend", default="auto")
    add_json_argument(ap)
    args = ap.parse_args()

    ds = SevenScenesDataset(args.data)
    n = len(ds)
    K = ds.intrinsics.scaled(W / 640, H / 480)
    held = np.linspace(args.feed // 2, n - 1 - args.feed // 2, args.eval).round().astype(int)
    held = [int(i - (i % args.feed) + args.feed // 2) for i in held]  # halfway between fed frames
    res: dict = {"width": W, "height": H, "backend": args.backend, "machine": machine_info()}
    rows = speed(ds, K, held, args.backend, args.repeats, res)

    # quality: fused map, held-out views
    mapper = OnlineMapper(MapConfig())
    fed = list(range(0, n, args.feed))
    keyframes = [i for i in fed if mapper.add_frame(ds[i]).keyframe]
    assert not set(keyframes) & set(held)
    view = mapper.gaussians()
    res["map_gaussians"], res["map_keyframes"] = len(view), len(keyframes)
    pose = ds[held[len(held) // 2]].pose
    t = time_ms(lambda: render_view(view, pose, K, W, H, backend=args.backend), args.repeats)
    res["fps_map"] = 1e3 / t["median_ms"]
    rows.append(("fused map", len(view), t["median_ms"], 1e3 / t["median_ms"]))
    per = [quality(render_view(view, ds[i].pose, K, W, H, backend=args.backend), ds[i]) for i in held]
    for key in per[0]:
        res[key] = float(np.mean([p[key] for p in per]))
    res["held_out_frames"] = held
    kq = [quality(render_view(view, ds[i].pose, K, W, H, backend=args.backend), ds[i]) for i in keyframes[::8]]
    res["keyframe_psnr"] = float(np.mean([p["psnr"] for p in kq]))
    res["keyframe_depth_delta_1_1"] = float(np.mean([p["depth_delta_1_1"] for p in kq]))

    print_table(rows, ["scene", "gaussians", "ms", "fps"])
    print()
    keys = ("psnr", "ssim", "depth_delta_1_1", "depth_abs_rel", "coverage", "keyframe_psnr", "keyframe_depth_delta_1_1")
    print_table([(k, res[k]) for k in keys], ["quality (held-out views unless keyframe_*)", "mean"])
    write_json(args.json, res)


if __name__ == "__main__":
    main()
