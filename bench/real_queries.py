"""Text queries on a real map: the 7-Scenes kitchen mapped with an embedded perception, heatmaps
from fixed keyframe poses beside the photos (a contact sheet PNG) and per-query score statistics.

Maps a fixed subset of the sequence (every ``--step``-th frame, resized to 512x384), then for each
query of a fixed list renders the per-Gaussian cosine scores (top-5 Gaussians per pixel, supp. B.2)
from the poses of fixed frames. A heatmap tile shows the score over the photo, scaled per query
from the map-wide median (transparent) to the map-wide 99.5th percentile (red); white rings mark the
query's 10 best Gaussians that project into that view. Variants switch the corrections of the
``conse`` backend on and off one at a time (the "before / after" of docs/perception.md).

Usage: ``python bench/real_queries.py [--variants default,baseline,...] [--step 5] [--sheet PNG]
[--json PATH]``. No timed target: perception milliseconds per keyframe are reported for the record.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _common import add_json_argument, machine_info, print_table, scene_gravity, write_json
from PIL import Image, ImageDraw

from embodiedsplat import MapConfig, OnlineMapper
from embodiedsplat.datasets import SevenScenesDataset, default_data_root
from embodiedsplat.frame import Frame
from embodiedsplat.perception import create_perception
from embodiedsplat.render import render_view

QUERIES = ["floor", "wall", "table", "chair", "cupboard", "counter", "television", "sink", "mug"]
VIEW_FRAMES = [0, 300, 660, 800]
"""Frames whose poses the heatmaps are rendered from (fixed; the photos are these frames; 660 is the
one of them that shows the sink and the worktop run with its fronts)."""

VARIANTS = {
    # name: (backend, options) -- "default" is the conse backend as shipped
    "baseline": ("conse-dense", {}),
    "structure": ("conse-dense", {"structure": True}),
    "indoor": ("conse-dense", {"indoor_words": True}),
    "centre": ("conse-dense", {"centre": True}),
    "segments": ("conse", {"structure": False, "indoor_words": False, "centre": False}),
    "default": ("conse", {}),
    # the default with its crop classifier on torch (the default runs it on onnxruntime where installed)
    "default-torch": ("conse", {"crop_backend": "torch"}),
    "default-no-cupboard-rule": ("conse", {"structure_options": {"cabinet_fronts": False}}),
    "default-no-worktop-rule": ("conse", {"structure_options": {"worktops": False}}),
    "default-estimated-gravity": ("conse", {}),
    # depth for sensor holes on known worktops (StructurePrior.fill_depth_holes), on / off
    "default-fill": ("conse", {"structure_options": {"fill_holes": True}}),
    "default-no-fill": ("conse", {"structure_options": {"fill_holes": False}}),
    "default-fill-walls": ("conse", {"structure_options": {"fill_holes": True, "fill_walls": True}}),
    # planar segments split by colour (GeometricSegmenter.color_refine): a screen on a wall is its own segment
    "default-color-refine": ("conse", {"segmenter_options": {"color_refine": True}}),
    # the default perception, queries and classify averaged over superpoints (MapConfig.smoothing)
    "default-superpoints": ("conse", {}),
}
MAP_OPTIONS = {"default-superpoints": {"smoothing": "superpoints"}}
"""MapConfig settings of a variant beside gravity and keyframe distance."""


def resized(frame: Frame, W: int, H: int) -> Frame:
    rgb = np.asarray(Image.fromarray(frame.rgb.numpy()).resize((W, H), Image.BILINEAR))
    depth = np.asarray(Image.fromarray(frame.depth.numpy()).resize((W, H), Image.NEAREST))
    K = frame.intrinsics.scaled(W / frame.width, H / frame.height)
    return Frame(rgb, depth.astype(np.float32), K, frame.pose, frame.timestamp)


def colormap(t: np.ndarray) -> np.ndarray:
    """[..] in [0, 1] -> [.., 3] uint8, dark blue -> yellow -> red (no matplotlib needed)."""
    stops = np.array([[20, 20, 120], [0, 160, 255], [255, 230, 0], [230, 20, 0]], dtype=np.float64)
    x = np.clip(t, 0, 1) * (len(stops) - 1)
    i = np.minimum(x.astype(int), len(stops) - 2)
    f = (x - i)[..., None]
    return (stops[i] * (1 - f) + stops[i + 1] * f).astype(np.uint8)


def run_variant(name: str, args, ds, gravity) -> tuple[dict, list]:
    backend, options = VARIANTS[name]
    t0 = time.perf_counter()
    perception = create_perception(backend, cache_dir=str(args.cache), threads=args.threads, **options)
    create_s = time.perf_counter() - t0
    g = None if name.endswith("estimated-gravity") else gravity
    mapper = OnlineMapper(MapConfig(gravity=g, keyframe_distance=args.keyframe_distance, **MAP_OPTIONS.get(name, {})),
                          perception)
    idx = list(range(0, len(ds), args.step))
    perc_ms = []
    t0, c0 = time.perf_counter(), time.process_time()
    for i in idx:
        rep = mapper.add_frame(resized(ds[i], 512, 384))
        if rep.keyframe:
            perc_ms.append(mapper.perception.last_timings["total"])
    map_s, map_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    q = perception.encode_text(QUERIES)
    scores = mapper.query(q)  # [M, Q]
    labels, _ = mapper.classify(q)
    view = mapper.gaussians()
    known = labels >= 0
    stats = {}
    for j, text in enumerate(QUERIES):
        s = scores[known, j]
        p50, p995 = float(s.quantile(0.5)), float(s.quantile(0.995))
        stats[text] = {
            "min": float(s.min()), "median": p50, "p99_5": p995, "max": float(s.max()), "span_p50_p99_5": p995 - p50,
            "classify_fraction": float((labels[known] == j).float().mean()),
        }
    # heatmaps from the fixed views
    W, H = args.tile
    tiles = []
    for vf in VIEW_FRAMES:
        fr = ds[vf]
        K = fr.intrinsics.scaled(W / fr.width, H / fr.height)
        out = render_view(view, fr.pose, K, W, H, gaussian_values=scores)
        photo = np.asarray(Image.fromarray(fr.rgb.numpy()).resize((W, H), Image.BILINEAR)).astype(np.float64)
        grey = photo.mean(-1, keepdims=True) * np.ones(3)
        row = [photo.astype(np.uint8)]
        cam = torch.linalg.inv(fr.pose)
        for j, text in enumerate(QUERIES):
            lo, hi = stats[text]["median"], stats[text]["p99_5"]
            t = ((out.values[..., j].numpy() - lo) / max(hi - lo, 1e-6)).clip(0, 1)
            a = (t**1.5 * 0.85)[..., None] * (out.alpha.numpy()[..., None] > 0.5)
            tile = Image.fromarray((grey * 0.6 * (1 - a) + colormap(t) * a).astype(np.uint8))
            d = ImageDraw.Draw(tile)
            top = torch.topk(scores[:, j], 10).indices
            pc = view.means[top].double() @ cam[:3, :3].T + cam[:3, 3]
            for x, y, z in pc.tolist():
                if z > 0.1:
                    u, v = K.fx * x / z + K.cx, K.fy * y / z + K.cy
                    if 0 <= u < W and 0 <= v < H:
                        d.ellipse([u - 3, v - 3, u + 3, v + 3], outline=(255, 255, 255))
            row.append(np.asarray(tile))
        tiles.append(row)
    result = {
        "backend": backend, "options": {k: v for k, v in options.items()}, "map_options": MAP_OPTIONS.get(name, {}),
        "space": perception.space,
        "gravity": "given" if g is not None else "estimated", "frames_mapped": len(idx),
        "keyframes": mapper.num_keyframes, "gaussians": len(mapper), "codebook": len(mapper.codebook),
        "create_s": create_s, "map_s": map_s, "map_cpu_s": map_cpu_s,  # CPU: all threads (numba's too)
        # end to end: perception + mapping of every frame (frames are read and resized inside the loop too)
        "keyframes_per_s": mapper.num_keyframes / map_s if map_s > 0 else None,
        "crop_backend": getattr(perception.extractor, "crop_backend", None),
        "perception_ms_median": float(np.median(perc_ms)) if perc_ms else None, "queries": stats,
    }
    return result, tiles


def contact_sheet(tiles_by_variant: dict, W: int, H: int) -> Image.Image:
    label_h = 14
    cols = 1 + len(QUERIES)
    rows = sum(len(t) for t in tiles_by_variant.values())
    sheet = Image.new("RGB", (cols * W, rows * (H + label_h)), (255, 255, 255))
    d = ImageDraw.Draw(sheet)
    r = 0
    for name, tiles in tiles_by_variant.items():
        for vi, row in enumerate(tiles):
            y = r * (H + label_h)
            for c, tile in enumerate(row):
                sheet.paste(Image.fromarray(tile), (c * W, y + label_h))
                text = f"{name} frame {VIEW_FRAMES[vi]}" if c == 0 else QUERIES[c - 1]
                d.text((c * W + 3, y + 1), text, fill=(0, 0, 0))
            r += 1
    return sheet


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data_root() / "7scenes-redkitchen")
    ap.add_argument("--variants", default="default", help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--step", type=int, default=5, help="map every STEP-th frame of the sequence")
    ap.add_argument("--keyframe-distance", type=float, default=0.1)
    ap.add_argument("--tile", type=int, nargs=2, default=(160, 120), metavar=("W", "H"))
    ap.add_argument("--sheet", type=Path, default=None, help="write the contact sheet PNG here")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/embodiedsplat-conse-cache"))
    ap.add_argument("--threads", type=int, default=None)
    add_json_argument(ap)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        sys.exit(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    ds = SevenScenesDataset(args.data)
    gravity = scene_gravity(args.data)
    results = {"machine": machine_info(), "queries": QUERIES, "view_frames": VIEW_FRAMES, "step": args.step,
               "variants": {}}
    tiles = {}
    rows = []
    for name in names:
        res, t = run_variant(name, args, ds, gravity)
        results["variants"][name] = res
        tiles[name] = t
        q = res["queries"]
        rows.append([name, res["keyframes"], res["perception_ms_median"],
                     *[f"{q[x]['span_p50_p99_5']:.2f}/{100 * q[x]['classify_fraction']:.0f}%" for x in QUERIES]])
        print(f"{name}: {res['keyframes']} keyframes, {res['gaussians']} Gaussians, map {res['map_s']:.0f} s "
              f"({res['keyframes_per_s']:.2f} keyframes/s, crops on {res['crop_backend']})",
              flush=True)
    print_table(rows, ["variant", "keyframes", "perception ms", *QUERIES])
    print("cells: score span median -> 99.5th percentile / share of the map classified as the query")
    if args.sheet is not None:
        sheet = contact_sheet(tiles, *args.tile)
        args.sheet.parent.mkdir(parents=True, exist_ok=True)
        sheet.quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(args.sheet, optimize=True)
        print(f"wrote {args.sheet} ({args.sheet.stat().st_size / 1024:.0f} KB)")
    write_json(args.json, results)


if __name__ == "__main__":
    main()
