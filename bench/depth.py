"""Depth from colour only (issue 17): the ``mvs`` depth source on real 7-Scenes, the map it builds, completion,
and the synthetic labelled benchmark with the depth withheld.

    python bench/depth.py [--frames 300] [--start 0] [--json out.json] [--no-sgbm] [--no-synthetic] [--no-completion] [--ablation]

Needs ``EMBODIEDSPLAT_DATA`` (the 7-Scenes sample ``7scenes-redkitchen``). Torch runs single-threaded
(``--threads``): the machine is shared, and the load average is reported beside every time.

1. **7-Scenes registration.** The sample's README gives one K (585 px) for colour and depth, but the two
   Kinect cameras are not registered: the colour camera's focal length is measured here (the photometric
   consistency of frame pairs warped with the sensor depth, best over 525 / 555 / 585 px), the sensor
   depth is reprojected into the colour camera, and the residual offset is measured (the shift of the
   registered depth that minimises the stereo depth's AbsRel). The ground truth is the registered sensor
   depth, compared on pixels valid in both.
2. **Stereo depth.** One ``OnlineMapper(depth_source="mvs")`` on the colour frames (colour K, no depth):
   every keyframe's estimated depth, at the mapper's confidence threshold ``mvs_confidence_min``, with the
   depth range the map gives: ``absrel``, ``rmse`` (m), ``delta_1_25``, ``coverage`` (fraction of GT pixels
   with depth), ``ms_per_keyframe`` (median CPU time of the estimating thread, ``time.thread_time``: the
   work without the waiting of a loaded machine; ``wall_ms_per_keyframe``: the mapper's "depth" stage),
   and the CPU time of the current configuration beside the previous one (``PREVIOUS``) on the same
   keyframes, alternately (``timing_vs_previous``: their ratio is what a loaded machine can measure). The OpenCV candidate (StereoSGBM on
   ``cv2.stereoRectify``-rectified pairs; the kept view with a 3-15 cm, most sideways baseline and the
   least rotation) is measured beside it.
3. **Maps.** The RGB-only map vs the RGB-D map (``depth_source="sensor"``) on the same frames: accuracy
   (RGB-only Gaussians to the nearest RGB-D one), completeness (the reverse), ``chamfer_cm`` (their mean),
   and the rendered depth of each map at held-out (non-key) views vs the registered sensor depth
   (fraction within delta < 1.1).
4. **Completion** on registered RGB-D keyframes: sensor holes and how many get filled; the error of
   filled pixels measured where the sensor had depth that was masked out on purpose (16 px squares).
5. **Synthetic labelled benchmark** (``embodiedsplat.synthetic``, realistic simulated perception): mIoU
   of the map built with the depth withheld (mvs) vs with it (sensor), same perceived frames.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from _common import add_json_argument, machine_info, print_table, write_json
from embodiedsplat import Frame, Intrinsics, MapConfig, OnlineMapper
from embodiedsplat.depth import CompletedDepth, PlaneSweepStereo
from embodiedsplat.depth.mvs import _box, _rays, _relative, working_gray
from embodiedsplat.depth.registry import stereo_from_config
from embodiedsplat.keyframes import KeyframeSelector

K_DEPTH = Intrinsics(585.0, 585.0, 320.0, 240.0)


def load(root: Path, i: int, K: Intrinsics, with_depth: bool = True) -> tuple[Frame, np.ndarray]:
    pose = np.loadtxt(root / f"frame-{i:06d}.pose.txt")
    rgb = np.array(Image.open(root / f"frame-{i:06d}.color.jpg"))
    depth = Frame.depth_from_uint16(np.array(Image.open(root / f"frame-{i:06d}.depth.png"))).numpy()
    return Frame(rgb, depth if with_depth else None, K, pose), depth


def register_depth(depth: np.ndarray, kd: Intrinsics, kc: Intrinsics, shift=(0, 0)) -> np.ndarray:
    """Sensor depth [H, W] of the depth camera ``kd`` -> the depth the colour camera ``kc`` sees (same centre,
    nearest pixel, z-buffer), moved by ``shift`` (dx, dy) colour pixels; 0 = none."""
    H, W = depth.shape
    v, u = np.nonzero(depth > 0)
    d = depth[v, u]
    uc = np.round((u - kd.cx) / kd.fx * kc.fx + kc.cx + shift[0]).astype(int)
    vc = np.round((v - kd.cy) / kd.fy * kc.fy + kc.cy + shift[1]).astype(int)
    ok = (uc >= 0) & (uc < W) & (vc >= 0) & (vc < H)
    out = np.full((H, W), np.inf, np.float32)
    np.minimum.at(out, (vc[ok], uc[ok]), d[ok])
    out[~np.isfinite(out)] = 0
    return out


def depth_metrics(pred: np.ndarray, gt: np.ndarray) -> dict:
    """AbsRel, RMSE, delta < 1.25 on pixels valid in both; coverage = fraction of valid GT pixels predicted."""
    g = gt > 0
    m = g & (pred > 0)
    p, t = pred[m].astype(np.float64), gt[m].astype(np.float64)
    if not m.any():
        return {"absrel": float("nan"), "rmse": float("nan"), "delta_1_25": float("nan"), "coverage": 0.0, "pixels": 0}
    return {"absrel": float(np.mean(np.abs(p - t) / t)), "rmse": float(np.sqrt(np.mean((p - t) ** 2))),
            "delta_1_25": float(np.mean(np.maximum(p / t, t / p) < 1.25)), "coverage": float(m.sum() / g.sum()),
            "pixels": int(m.sum())}


def pooled(rows: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    """Metrics over all pixels of all frames together (coverage: the mean per frame)."""
    p = np.concatenate([r[0].ravel() for r in rows])
    g = np.concatenate([r[1].ravel() for r in rows])
    out = depth_metrics(p, g)
    out["coverage"] = float(np.mean([depth_metrics(a, b)["coverage"] for a, b in rows]))
    return out


# ------------------------------------------------------------------ 1. registration
def photometric_focal(root: Path, pairs, candidates=(525.0, 555.0, 585.0)) -> dict:
    """Mean ZNCC (7 x 7, 320 px) of colour pairs warped with the sensor depth, per colour focal length."""
    out = {}
    for fx in candidates:
        kc = Intrinsics(fx, fx, 320.0, 240.0)
        z = []
        for a, b in pairs:
            cur, d = load(root, a, kc)
            ref, _ = load(root, b, kc)
            gt = torch.from_numpy(register_depth(d, K_DEPTH, kc))
            g1, K1 = working_gray(cur.rgb, kc, 320, "cpu")
            g2, K2 = working_gray(ref.rgb, kc, 320, "cpu")
            h, w = g1.shape
            gs = F.interpolate(gt[None, None], size=(h, w), mode="nearest")[0, 0]
            A, B = _relative(ref.pose, cur.pose, K2, "cpu")
            P = A @ (_rays(K1, h, w, "cpu") * gs.reshape(-1)) + B[:, None]
            uv = (P[:2] / P[2:].clamp_min(1e-6)).T.reshape(1, h, w, 2)
            grid = (uv + 0.5) / torch.tensor([w, h]) * 2 - 1
            wr = F.grid_sample(g2[None, None], grid, align_corners=False)
            c = g1[None, None]
            mr, mc = _box(wr, 7), _box(c, 7)
            cov = _box(wr * c, 7) - mr * mc
            den = torch.sqrt((_box(wr * wr, 7) - mr * mr).clamp_min(0) * (_box(c * c, 7) - mc * mc).clamp_min(0) + 1e-8)
            zn = (cov / den)[0, 0]
            z.append(float(zn[gs > 0].mean()))
        out[str(int(fx))] = float(np.mean(z))
    return out


# ------------------------------------------------------------------ OpenCV candidate
def sgbm_depth(cur: Frame, ref_rgb: np.ndarray, ref_pose: torch.Tensor, width: int, num_disp: int = 64):
    """StereoSGBM on the cv2.stereoRectify-rectified (cur, ref) pair at ``width`` px -> depth [H, W] of
    ``cur`` (0 = none), or None when the baseline is mostly vertical (SGBM matches along rows)."""
    import cv2

    H, W = cur.height, cur.width
    s = width / W
    h, w = round(H * s), width
    Kc = cur.intrinsics.scaled(w / W, h / H)
    Km = np.array([[Kc.fx, 0, Kc.cx], [0, Kc.fy, Kc.cy], [0, 0, 1]])
    rel = (torch.linalg.inv(ref_pose.double()) @ cur.pose.double()).numpy()  # cur camera -> ref camera
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(Km, None, Km, None, (w, h), rel[:3, :3], rel[:3, 3],
                                                flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    if abs(P2[1, 3]) > abs(P2[0, 3]):
        return None
    g1 = cv2.resize(cv2.cvtColor(cur.rgb.numpy(), cv2.COLOR_RGB2GRAY), (w, h), interpolation=cv2.INTER_AREA)
    g2 = cv2.resize(cv2.cvtColor(ref_rgb, cv2.COLOR_RGB2GRAY), (w, h), interpolation=cv2.INTER_AREA)
    m1 = cv2.initUndistortRectifyMap(Km, None, R1, P1, (w, h), cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(Km, None, R2, P2, (w, h), cv2.CV_32FC1)
    r1, r2 = cv2.remap(g1, *m1, cv2.INTER_LINEAR), cv2.remap(g2, *m2, cv2.INTER_LINEAR)
    flip = P2[0, 3] > 0  # the reference is on the left: mirror both so the current one is the left image
    if flip:
        r1, r2 = r1[:, ::-1].copy(), r2[:, ::-1].copy()
    bs = 5
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disp, blockSize=bs, P1=8 * bs * bs,
                                 P2=32 * bs * bs, uniquenessRatio=10, speckleWindowSize=50, speckleRange=2,
                                 disp12MaxDiff=1)
    disp = sgbm.compute(r1, r2).astype(np.float32) / 16.0
    if flip:
        disp = disp[:, ::-1]
    f, cx, cy = P1[0, 0], P1[0, 2], P1[1, 2]
    base = abs(P2[0, 3] / P2[0, 0])
    v, u = np.nonzero(disp > 0.5)
    z = f * base / disp[v, u]
    keep = (z > 0.1) & (z < 10.0)  # the map's valid depth range
    v, u, z = v[keep], u[keep], z[keep]
    X = np.stack([(u - cx) / f * z, (v - cy) / P1[1, 1] * z, z])  # rectified current camera
    Xc = R1.T @ X                                                  # current camera
    ok = Xc[2] > 1e-3
    uu = np.round(Xc[0, ok] / Xc[2, ok] * Kc.fx + Kc.cx).astype(int)
    vv = np.round(Xc[1, ok] / Xc[2, ok] * Kc.fy + Kc.cy).astype(int)
    zz = Xc[2, ok]
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    out = np.full((h, w), np.inf, np.float32)
    np.minimum.at(out, (vv[inside], uu[inside]), zz[inside])
    out[~np.isfinite(out)] = 0
    return np.array(Image.fromarray(out).resize((W, H), Image.NEAREST))


def views_of(src):
    return list(src.views)


def sgbm_reference(views, pose: torch.Tensor):
    """The view with a 3-15 cm baseline that is most sideways (not along the optical axis) per degree of
    relative rotation, or None (larger baselines with this hand-held motion rectify badly)."""
    best, score = None, 0.0
    for v in views:
        rel = torch.linalg.inv(v.pose.double()) @ pose.double()
        t = rel[:3, 3]
        angle = float(torch.arccos(((torch.trace(rel[:3, :3]) - 1) / 2).clamp(-1, 1))) * 180 / np.pi
        side = float(t[:2].norm())
        if not 0.03 <= float(t.norm()) <= 0.15:
            continue
        sc = side / float(t.norm()) / (1.0 + angle / 5.0)
        if sc > score:
            best, score = v, sc
    return best


# ------------------------------------------------------------------ 2 + 3. stereo depth and maps
def run_stream(root: Path, frames: list[int], kc: Intrinsics, shift, sgbm: bool, log) -> dict:
    cfg = MapConfig(depth_source="mvs")
    rgb_only = OnlineMapper(cfg)
    rgbd = OnlineMapper(MapConfig(depth_source="sensor"))
    src = rgb_only.depth_sources["mvs"]
    captured: list = []
    original = src.estimate

    cpu_ms: list[float] = []

    def spy(frame, depth_range=None):  # what the mapper's source returns, unchanged
        c0 = time.thread_time()   # CPU time of this thread: the work, without the waiting of a loaded machine
        est = original(frame, depth_range)
        if not est.reference_only:
            cpu_ms.append((time.thread_time() - c0) * 1e3)
        captured.append((frame, est, depth_range, [(v.pose.clone(), v) for v in src.views]))
        return est

    src.estimate = spy
    mvs_rows, sgbm_rows, ms, sgbm_ms, reports, held_out = [], [], [], [], [], []
    ref_rgb: dict[int, np.ndarray] = {}
    kf_ranges: list[tuple[int, tuple]] = []
    threads = torch.get_num_threads()
    for i in frames:
        f_rgb, d = load(root, i, kc, with_depth=False)
        f_d = Frame(f_rgb.rgb, d, K_DEPTH, f_rgb.pose)
        n = len(captured)
        r = rgb_only.add_frame(f_rgb)
        rgbd.add_frame(f_d)
        torch.set_num_threads(threads)  # as the server does (threads.py): numba's OpenMP pool can move it
        if not r.keyframe:
            if i % 25 == 12:
                held_out.append(i)
            continue
        reports.append(r)
        if len(captured) > n:
            kf_ranges.append((i, captured[-1][2]))
        ref_rgb[id(src.views[-1])] = f_rgb.rgb.numpy()
        if r.reference_only or len(captured) == n:
            continue
        _, est, _, views = captured[-1]
        gt = register_depth(d, K_DEPTH, kc, shift)
        mvs_rows.append((est.depth.numpy(), gt))
        ms.append(r.timings_ms["depth"])
        if sgbm:  # the kept view best suited to row rectification: a sideways baseline, little rotation
            best = sgbm_reference([v for v in views_of(src) if id(v) in ref_rgb and v is not src.views[-1]], f_rgb.pose)
            if best is not None:
                t0 = time.perf_counter()
                sd = sgbm_depth(f_rgb, ref_rgb[id(best)], best.pose, 320)
                sgbm_ms.append((time.perf_counter() - t0) * 1e3)
                sgbm_rows.append((sd if sd is not None else np.zeros_like(gt), gt))
    log(f"  {len(reports)} keyframes, {sum(r.reference_only for r in reports)} reference-only; "
        f"RGB-only map {len(rgb_only)} Gaussians, RGB-D map {len(rgbd)}")
    out = {"keyframe_ranges": kf_ranges, "mvs": pooled(mvs_rows) | {"ms_per_keyframe": float(np.median(ms)), "keyframes": len(mvs_rows),
                                      "cpu_ms_per_keyframe": float(np.median(cpu_ms))},
           "rows": mvs_rows, "reference_only_frames": [r.frame_index for r in reports if r.reference_only]}
    if sgbm_rows:
        out["sgbm"] = {"ms_per_keyframe": float(np.median(sgbm_ms)), "keyframes": len(sgbm_rows)}
        out["sgbm_rows"] = sgbm_rows
    out["mappers"], out["held_out"] = (rgb_only, rgbd), held_out
    return out


PREVIOUS = dict(planes=64, references=3, history=8, aggregate=5, geo_tolerance=0.0, confidence_min=0.3,
                max_plane_step=1e9, select="score", lone_reference=0.7)
"""The configuration before issue 17's second round (64 planes, 3 of 8 references, 5 x 5 aggregation, no
geometric check, threshold 0.3): timed beside the current one."""


SCORE_16 = {"select": "score", "history": 16, "lone_reference": 0.7}
"""Session 6's first selection: the best 5 of the last 16 keyframes by overlap x parallax, a lone reference 0.7."""

ABLATION = {
    "previous": PREVIOUS,
    "32 planes": PREVIOUS | {"planes": 32},
    "32 planes, 4 of 16 references": PREVIOUS | {"planes": 32, "history": 16, "references": 4},
    "24+ planes, 5 of 16, 9 x 9, threshold 0.1, no geometric check": SCORE_16 | {"geo_tolerance": 0.0},
    "+ geometric check": SCORE_16,
}
"""Steps from the previous configuration to the current one (``--ablation``); the rest are the defaults."""


def replay(root: Path, keyframes: list[tuple[int, tuple]], kc: Intrinsics, shift, sources: dict) -> dict:
    """Each of ``sources`` (name -> fresh stereo source) estimates the stream's keyframes in turn, with the
    depth ranges the mapper gave and its own estimates as the references' depths, alternately (so all see
    the same machine load): pooled metrics against the registered GT shifted by ``shift`` and the median
    CPU time (this thread) per keyframe."""
    rows = {name: [] for name in sources}
    times = {name: [] for name in sources}
    for i, depth_range in keyframes:
        f, d = load(root, i, kc, with_depth=False)
        gt = np.roll(register_depth(d, K_DEPTH, kc), (shift[1], shift[0]), (0, 1))
        for name, src in sources.items():
            if not src.views:
                src.observe(f)
                continue
            c0 = time.thread_time()
            est = src.estimate(f, depth_range)
            dt = (time.thread_time() - c0) * 1e3
            src.observe(f, est)
            if not est.reference_only:
                times[name].append(dt)
                rows[name].append((est.depth.numpy(), gt))
    return {name: pooled(rows[name]) | {"cpu_ms": float(np.median(times[name])), "keyframes": len(times[name])}
            for name in sources}


def interleaved_timing(root: Path, keyframes: list[tuple[int, tuple]], kc: Intrinsics, cfg: MapConfig,
                       shift=(0, 0)) -> dict:
    """CPU time (this thread) per keyframe of the current ``mvs`` source (numba kernels on this CPU), of
    the same configuration on the torch backend (the reference, the CUDA path; the CPU path before session 6)
    and of ``PREVIOUS`` on the same keyframes, alternately (see :func:`replay`), with their ratios and metrics."""
    r = replay(root, keyframes, kc, shift, {
        "current": stereo_from_config(cfg),
        "current_torch": stereo_from_config(cfg, backend="torch"),
        "previous": PlaneSweepStereo(width=cfg.mvs_width, depth_range=cfg.mvs_depth_range, **PREVIOUS)})
    cur, tor, prev = r["current"]["cpu_ms"], r["current_torch"]["cpu_ms"], r["previous"]["cpu_ms"]
    return {"cpu_ms_current": cur, "cpu_ms_torch_backend": tor, "cpu_ms_previous": prev, "ratio": cur / prev,
            "ratio_vs_torch_backend": cur / tor, "keyframes": r["current"]["keyframes"],
            "current_metrics": r["current"], "torch_backend_metrics": r["current_torch"], "previous_metrics": r["previous"]}


def compare_maps(rgb_only: OnlineMapper, rgbd: OnlineMapper, root: Path, held_out: list[int], kc: Intrinsics,
                 shift) -> dict:
    from scipy.spatial import cKDTree

    from embodiedsplat.render import render_view

    a = rgb_only.gaussians().means.numpy().astype(np.float64)
    b = rgbd.gaussians().means.numpy().astype(np.float64)
    rng = np.random.default_rng(0)
    a_s = a[rng.choice(len(a), min(len(a), 100_000), replace=False)] if len(a) else a
    b_s = b[rng.choice(len(b), min(len(b), 100_000), replace=False)]
    acc = cKDTree(b).query(a_s)[0] if len(a) else np.array([np.nan])
    comp = cKDTree(a).query(b_s)[0] if len(a) else np.array([np.inf])
    out = {"accuracy_cm": 100 * float(np.mean(acc)), "accuracy_median_cm": 100 * float(np.median(acc)),
           "completeness_cm": 100 * float(np.mean(comp)), "completeness_median_cm": 100 * float(np.median(comp)),
           "completeness_within_5cm": float(np.mean(comp < 0.05)), "accuracy_within_5cm": float(np.mean(acc < 0.05))}
    out["chamfer_cm"] = 0.5 * (out["accuracy_cm"] + out["completeness_cm"])
    scale = 0.25  # render at 160 x 120
    ks = kc.scaled(scale)
    for name, m in (("rgb_only", rgb_only), ("rgbd", rgbd)):
        good, total, covered = 0, 0, []
        for i in held_out:
            _, d = load(root, i, kc)
            gt = register_depth(d, K_DEPTH, kc, shift)
            gt = np.array(Image.fromarray(gt).resize((160, 120), Image.NEAREST))
            pose = torch.from_numpy(np.loadtxt(root / f"frame-{i:06d}.pose.txt"))
            r = render_view(m.gaussians(), pose, ks, 160, 120)
            dep = torch.where(r.alpha > 0.5, r.depth, torch.zeros_like(r.depth)).numpy()
            v = (gt > 0) & (dep > 0)
            good += int((np.maximum(dep[v] / gt[v], gt[v] / dep[v]) < 1.1).sum())
            total += int(v.sum())
            covered.append(float(v.sum() / max((gt > 0).sum(), 1)))
        out[f"render_delta_1_1_{name}"] = good / max(total, 1)
        out[f"render_coverage_{name}"] = float(np.mean(covered)) if covered else 0.0
    out["held_out_views"] = len(held_out)
    return out


def measure_shift(rows, radius: int = 16, step: int = 4) -> dict:
    """The shift (dx, dy) of the registered GT that minimises the stereo AbsRel (the residual misregistration)."""
    best, table = None, {}
    for dx in range(-radius, radius + 1, step):
        for dy in range(-radius, radius + 1, step):
            rel = []
            for pred, gt in rows:
                g = np.roll(gt, (dy, dx), (0, 1))
                m = (g > 0) & (pred > 0)
                rel.append(np.abs(pred[m] - g[m]) / g[m])
            v = float(np.concatenate(rel).mean())
            table[f"{dx},{dy}"] = v
            if best is None or v < best[0]:
                best = (v, dx, dy)
    return {"dx": best[1], "dy": best[2], "absrel_at_best": best[0], "absrel_at_zero": table["0,0"]}


# ------------------------------------------------------------------ 4. completion
def run_completion(root: Path, frames: list[int], kc: Intrinsics, shift, log) -> dict:
    cfg = MapConfig(depth_source="completion")
    comp: CompletedDepth = CompletedDepth(stereo_from_config(cfg), cfg.depth_min, cfg.depth_max)
    sel = KeyframeSelector(cfg.keyframe_distance)
    rng = np.random.default_rng(0)
    holes = filled = 0
    masked_rows, hole_fraction = [], []
    for i in frames:
        pose = torch.from_numpy(np.loadtxt(root / f"frame-{i:06d}.pose.txt"))
        if not sel.is_keyframe(pose):
            sel.commit(pose, False)
            continue
        f, d = load(root, i, kc, with_depth=False)
        reg = register_depth(d, K_DEPTH, kc, shift)
        # mask 16 px squares of valid sensor depth (about 10 % of the pixels): the truth there is known
        H, W = reg.shape
        mask = np.zeros_like(reg, bool)
        for _ in range(120):
            y, x = rng.integers(0, H - 16), rng.integers(0, W - 16)
            mask[y:y + 16, x:x + 16] = True
        mask &= reg > 0
        sensor = np.where(mask, 0.0, reg).astype(np.float32)
        frame = Frame(f.rgb, sensor, kc, f.pose)
        est = comp.estimate(frame)
        comp.observe(frame, est)
        sel.commit(pose, True)
        if not est.stats.get("references"):
            continue
        natural = (reg <= 0)
        got = est.depth.numpy()
        holes += int(natural.sum())
        filled += int((natural & (got > 0)).sum())
        hole_fraction.append(float(natural.mean()))
        masked_rows.append((np.where(mask, got, 0), np.where(mask, reg, 0)))
    m = pooled(masked_rows)
    log(f"  completion: {len(masked_rows)} keyframes, sensor holes filled {100 * filled / max(holes, 1):.1f}%, "
        f"masked pixels filled {100 * m['coverage']:.1f}% at AbsRel {m['absrel']:.3f}")
    return {"sensor_hole_fraction": float(np.mean(hole_fraction)), "holes_filled": filled / max(holes, 1),
            "masked": m, "keyframes": len(masked_rows)}


# ------------------------------------------------------------------ 5. synthetic labelled benchmark
def run_synthetic(seed: int, n_frames: int, log) -> dict:
    from embodiedsplat.datasets import ScanNetDataset, read_labelled_ply
    from embodiedsplat.evaluation import ObservedPoints, class_subset, evaluate_map, prompts
    from embodiedsplat.synthetic import SceneSpec, generate_scene
    from embodiedsplat.synthetic.perception import Faults, SimulatedPerception

    with tempfile.TemporaryDirectory() as tmp:
        g = generate_scene(Path(tmp) / "scene", SceneSpec(seed=seed, n_frames=n_frames))
        gt = read_labelled_ply(g.gt_path)
        ds = ScanNetDataset(g.root)
        obs = ObservedPoints(gt.points)
        perception = SimulatedPerception(g.root, Faults(), seed=0, mode="realistic")
        ids, names = class_subset(19)
        emb = perception.encode_text(prompts(names))
        frames = []
        for f in ds:
            obs.add(f)
            out = perception.process(f)
            if out.has_perception and out.embedding_space is None:
                out = out.with_perception(out.instance_ids, out.instance_features, perception.space)
            frames.append(out)
        res = {}
        for name, source, strip in (("rgbd", "sensor", False), ("rgb_only", "mvs", True)):
            m = OnlineMapper(MapConfig(depth_source=source, semantic_weight_dtype="float16"))
            ref_only = 0
            for f in frames:
                r = m.add_frame(f.with_depth(None) if strip else f)
                ref_only += r.reference_only
            r = evaluate_map(m, gt, ids, names, None, class_embeddings=emb, observed=obs.mask)
            res[name] = {"miou": r.scores.miou, "miou_observed": r.observed_scores.miou,
                         "coverage": r.scores.coverage, "num_gaussians": len(m), "reference_only": ref_only}
            log(f"  synthetic seed {seed} {name}: mIoU {100 * r.scores.miou:.2f}  observed "
                f"{100 * r.observed_scores.miou:.2f}  M {len(m)}")
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=300, help="7-Scenes frames streamed: START..START+N-1")
    ap.add_argument("--start", type=int, default=0, help="first 7-Scenes frame streamed")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-sgbm", action="store_true", help="skip the OpenCV StereoSGBM candidate")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--no-completion", action="store_true")
    ap.add_argument("--ablation", action="store_true", help="also replay the steps from the previous stereo "
                    "configuration to the current one (ABLATION) on the same keyframes")
    ap.add_argument("--synthetic-frames", type=int, default=100)
    add_json_argument(ap)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    root = Path(os.environ.get("EMBODIEDSPLAT_DATA", "/work/shared/data")) / "7scenes-redkitchen"
    if not (root / "frame-000000.color.jpg").exists():
        print(f"no 7-Scenes sample at {root} (set EMBODIEDSPLAT_DATA)", file=sys.stderr)
        return 2

    def log(msg):
        print(msg, flush=True)

    load0 = os.getloadavg()[0]
    frames = list(range(args.start, args.start + args.frames))
    log("1. registration of 7-Scenes colour and depth")
    focal = photometric_focal(root, [(500, 490), (200, 190), (700, 690)])
    fx = float(max(focal, key=focal.get))
    kc = Intrinsics(fx, fx, 320.0, 240.0)
    log(f"  mean ZNCC at the sensor depth per colour focal: {focal} -> colour fx = {fx:g}")
    log("2./3. stereo depth and maps")
    t0 = time.perf_counter()
    stream = run_stream(root, frames, kc, (0, 0), not args.no_sgbm, log)
    rows = stream.pop("rows")
    shift = measure_shift(rows)
    dxy = (shift["dx"], shift["dy"])
    log(f"  residual colour/depth offset after registration: dx {shift['dx']} dy {shift['dy']} px "
        f"(AbsRel {shift['absrel_at_zero']:.3f} -> {shift['absrel_at_best']:.3f}); the GT below is shifted by it")
    unshifted = stream["mvs"]
    mvs = pooled([(p, np.roll(g, (dxy[1], dxy[0]), (0, 1))) for p, g in rows])
    mvs |= {k: unshifted[k] for k in ("ms_per_keyframe", "cpu_ms_per_keyframe", "keyframes")}
    stream["mvs"] = mvs
    if "sgbm_rows" in stream:
        stream["sgbm"] |= pooled([(p, np.roll(g, (dxy[1], dxy[0]), (0, 1))) for p, g in stream.pop("sgbm_rows")])
    # before the maps are rendered: a numba-parallel kernel's OpenMP runtime resets torch's thread count
    torch.set_num_threads(args.threads)
    keyframe_ranges = stream.pop("keyframe_ranges")
    timing = interleaved_timing(root, keyframe_ranges, kc, MapConfig(depth_source="mvs"), dxy)
    if args.ablation:
        cfg = MapConfig(depth_source="mvs")
        steps = {name: PlaneSweepStereo(width=cfg.mvs_width, depth_range=cfg.mvs_depth_range, **kw)
                 for name, kw in ABLATION.items()} | {"current": stereo_from_config(cfg)}
        ablation = replay(root, keyframe_ranges, kc, dxy, steps)
        print_table([(n, f"{m['absrel']:.3f}", f"{m['delta_1_25']:.3f}", f"{m['coverage']:.3f}", f"{m['cpu_ms']:.0f}")
                     for n, m in ablation.items()], ["configuration", "AbsRel", "d<1.25", "coverage", "CPU ms"])
    rgb_only, rgbd = stream.pop("mappers")
    stream["maps"] = compare_maps(rgb_only, rgbd, root, stream.pop("held_out"), kc, dxy)
    stream["maps"]["gaussians_rgb_only"], stream["maps"]["gaussians_rgbd"] = len(rgb_only), len(rgbd)
    torch.set_num_threads(args.threads)
    log(f"  CPU ms per keyframe, interleaved on the same keyframes: current {timing['cpu_ms_current']:.0f}, same "
        f"configuration on the torch backend {timing['cpu_ms_torch_backend']:.0f} (ratio "
        f"{timing['ratio_vs_torch_backend']:.2f}), previous configuration {timing['cpu_ms_previous']:.0f} "
        f"(ratio {timing['ratio']:.2f})")
    for name, key in (("current", "current_metrics"), ("torch backend", "torch_backend_metrics"),
                      ("previous", "previous_metrics")):
        m = timing[key]
        log(f"    {name}: AbsRel {m['absrel']:.3f}  d<1.25 {m['delta_1_25']:.3f}  coverage {m['coverage']:.3f}")
    res = {"machine": machine_info(), "load_average_start": load0, "threads": args.threads, "frames": args.frames,
           "start": args.start,
           "colour_focal_zncc": focal, "colour_fx": fx, "residual_shift_px": shift,
           "working_resolution": [MapConfig().mvs_width, round(480 * MapConfig().mvs_width / 640)],
           "confidence_threshold": MapConfig().mvs_confidence_min,
           "absrel": mvs["absrel"], "rmse": mvs["rmse"], "delta_1_25": mvs["delta_1_25"], "coverage": mvs["coverage"],
           "ms_per_keyframe": mvs["cpu_ms_per_keyframe"], "wall_ms_per_keyframe": mvs["ms_per_keyframe"],
           "chamfer_cm": stream["maps"]["chamfer_cm"],
           "timing_vs_previous": timing, "ablation": ablation if args.ablation else None, "mvs": mvs, "mvs_unshifted_gt": unshifted, "maps": stream["maps"], "reference_only_frames": stream["reference_only_frames"]}
    if "sgbm" in stream:
        res["sgbm"] = stream["sgbm"]
    res["stream_s"] = time.perf_counter() - t0
    rows = [(f"mvs (plane sweep, {PlaneSweepStereo().backend})", mvs["absrel"], mvs["rmse"], mvs["delta_1_25"],
             mvs["coverage"], mvs["ms_per_keyframe"])]
    log(f"  mvs CPU time per keyframe (this thread): {mvs['cpu_ms_per_keyframe']:.0f} ms; wall {mvs['ms_per_keyframe']:.0f} ms")
    if "sgbm" in stream:
        s = stream["sgbm"]
        rows.append(("sgbm (OpenCV, 320 px, best ref)", s["absrel"], s["rmse"], s["delta_1_25"], s["coverage"],
                     s["ms_per_keyframe"]))
    print_table([(r[0], *[f"{v:.3f}" for v in r[1:5]], f"{r[5]:.0f}") for r in rows],
                ["depth", "AbsRel", "RMSE m", "d<1.25", "coverage", "ms/keyframe"])
    mp = stream["maps"]
    log(f"  maps: accuracy {mp['accuracy_cm']:.1f} cm (median {mp['accuracy_median_cm']:.1f}), completeness "
        f"{mp['completeness_cm']:.1f} cm (median {mp['completeness_median_cm']:.1f}), chamfer {mp['chamfer_cm']:.1f} cm; "
        f"rendered depth d<1.1 at {mp['held_out_views']} held-out views: RGB-only {mp['render_delta_1_1_rgb_only']:.3f} "
        f"(coverage {mp['render_coverage_rgb_only']:.2f}), RGB-D {mp['render_delta_1_1_rgbd']:.3f}")
    if not args.no_completion:
        log("4. completion")
        res["completion"] = run_completion(root, frames, kc, dxy, log)
    if not args.no_synthetic:
        log("5. synthetic labelled benchmark, depth withheld")
        res["synthetic"] = run_synthetic(0, args.synthetic_frames, log)
    res["load_average_end"] = os.getloadavg()[0]
    log(f"load average {load0:.2f} at the start, {res['load_average_end']:.2f} at the end")
    write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
