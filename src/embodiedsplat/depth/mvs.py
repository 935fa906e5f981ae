"""``mvs``: training-free multi-view stereo from the stream's own keyframes (plane sweep, ZNCC).

FreeSplat++ predicts the depth of a frame by plane-sweep stereo against nearby views with a trained
network (supp. A "Local gaussian triplets"); its weights are not available offline, so this is the
classical, training-free counterpart of the same idea:

1. reference views: among the recent keyframes (too small a baseline relative to the expected depth,
   or too little overlap with the current view at that depth, is no reference), those that together
   see most of the current view twice, weighted by parallax (a fast turn needs older views that see
   the side it turns to);
2. a plane sweep in inverse depth over the scene's depth range (from the map when it has one): each
   reference is warped onto the current view for every plane (one ``grid_sample``) and compared by
   zero-mean normalised cross-correlation (ZNCC) over a square window (ZNCC is invariant to the
   exposure changes of a moving camera);
3. the costs of the references are averaged and aggregated over a second window (a box filter of
   each plane's cost); the winning plane is refined to sub-plane accuracy by a parabola through its
   neighbours;
4. a confidence per pixel in [0, 1], the product of: match quality (ZNCC of the winner), uniqueness
   (gap to the best plane outside the winner's neighbourhood), texture (ZNCC is undefined on flat
   patches), parallax (a +-5 % depth change must move the pixel >= 0.5 px in some reference:
   pure rotation and tiny baselines give ~0 here), multi-view consistency (every reference's own
   winner within three planes of the joint one) and geometric consistency (the estimate, moved into a
   reference, against the depth that reference's keyframe got: agreeing raises the confidence,
   contradicting lowers it).

Poses are metric, so the depth is metric. Everything is torch on the map's device (CPU tested).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..backends import resolve_backend
from ..errors import ConfigError
from ..frame import Intrinsics
from ._mvs_numba import (agreement_numba, box_numba, joint_numba, luma_area_numba, upsample_numba, winner_numba,
                         zncc_cost_numba)
from .base import DepthEstimate, DepthSource

REFERENCE_ONLY_NOTE = ("reference only: no earlier keyframe with enough baseline and overlap to match against; "
                       "the frame is kept as a stereo reference and adds no Gaussians")


@dataclass
class StereoView:
    """A keyframe kept as a stereo reference (working resolution)."""

    gray: torch.Tensor      # [h, w] float32 in [0, 1]
    pose: torch.Tensor      # [4, 4] float64 camera-to-world
    K: Intrinsics           # intrinsics of ``gray``
    depth: torch.Tensor | None = None  # [h, w] float32 metres its keyframe got (0 = none), or None


def working_gray(rgb: torch.Tensor, K: Intrinsics, width: int, device, backend: str = "torch"
                 ) -> tuple[torch.Tensor, Intrinsics]:
    """Luma of ``rgb`` ([H, W, 3] uint8) area-resized to ``width`` columns -> ([h, w] float32, intrinsics).
    ``backend`` "numba": one pass over the uint8 image (CPU ``rgb`` and ``device``)."""
    H, W = int(rgb.shape[0]), int(rgb.shape[1])
    w = max(8, min(int(width), W))
    h = max(8, min(H, round(H * w / W)))
    if backend == "numba" and rgb.device.type == "cpu" and rgb.dtype == torch.uint8:
        return luma_area_numba(rgb, h, w).to(device), K.scaled(w / W, h / H)
    x = rgb.to(device).permute(2, 0, 1)[None].float() / 255.0
    luma = (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2])[:, None]  # [1, 1, H, W]
    if (h, w) != (H, W):
        luma = F.interpolate(luma, size=(h, w), mode="area")
    return luma[0, 0].contiguous(), K.scaled(w / W, h / H)


def _window_sum(x: torch.Tensor, k: int, dim: int) -> torch.Tensor:
    """Sums of k consecutive entries along ``dim`` (-1 or -2): length n - k + 1 for n entries. A few
    shifted adds (sums of 1, 2, 4, ... entries, combined greedily), cheaper on a CPU than a cumulative sum."""
    n = x.shape[dim] - k + 1
    sums, width = {1: x}, 1
    while 2 * width <= k:
        s = sums[width]
        m = s.shape[dim] - width
        sums[2 * width] = s.narrow(dim, 0, m) + s.narrow(dim, width, m)
        width *= 2
    out, offset = None, 0
    for width in sorted(sums, reverse=True):
        if k - offset >= width:
            piece = sums[width].narrow(dim, offset, n)
            out = piece if out is None else out + piece
            offset += width
    return out


def _inverse_count(h: int, w: int, k: int, device, dtype) -> torch.Tensor:
    """[h, w]: 1 / the number of pixels of each pixel's k x k window that lie inside the image."""
    p = k // 2

    def count(n):
        i = torch.arange(n, device=device)
        return ((i + p + 1).clamp_max(n) - (i - p).clamp_min(0)).to(dtype)

    return 1.0 / (count(h)[:, None] * count(w)[None, :])


def _box(x: torch.Tensor, k: int) -> torch.Tensor:
    """Mean over a k x k window (separable, shifted adds; borders average the pixels inside). x: [..., h, w]."""
    if k <= 1:
        return x
    p = k // 2
    s = _window_sum(_window_sum(F.pad(x, (p, p, p, p)), k, -1), k, -2)
    return s * _inverse_count(x.shape[-2], x.shape[-1], k, x.device, x.dtype)


def _rays(K: Intrinsics, h: int, w: int, device) -> torch.Tensor:
    """Unit-depth camera rays [3, h*w] float32 of the pixel centres."""
    v, u = torch.meshgrid(torch.arange(h, device=device, dtype=torch.float32),
                          torch.arange(w, device=device, dtype=torch.float32), indexing="ij")
    return torch.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, torch.ones_like(u)]).reshape(3, -1)


def _relative(ref_pose: torch.Tensor, cur_pose: torch.Tensor, K_ref: Intrinsics, device):
    """Projection of current-camera points into the reference: (K_r R [3, 3], K_r t [3]) float32."""
    rel = torch.linalg.inv(ref_pose.double()) @ cur_pose.double()  # current camera -> reference camera
    Kr = K_ref.matrix()
    return (Kr @ rel[:3, :3]).to(device, torch.float32), (Kr @ rel[:3, 3]).to(device, torch.float32)


def _zncc_cost(c: torch.Tensor, mu_c: torch.Tensor, var_c: torch.Tensor, ref: StereoView, a: torch.Tensor,
               b: torch.Tensor, inv_h: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Matching cost of the current view (luma ``c`` [h, w], its k x k window mean / variance) against
    ``ref`` at S inverse-depth hypotheses per pixel ``inv_h`` ([S, N], N = h * w); ``a`` [3, N], ``b``
    [3, 1]: the projection of the pixel's point at depth d into the reference pixels, a * d + b.
    Returns (cost [S, h, w] = (1 - ZNCC) / 2 in [0, 1], 1 where not seen; seen [S, h, w] bool)."""
    h, w = c.shape
    S = inv_h.shape[0]
    rh, rw = ref.gray.shape
    # the projection straight to grid_sample's normalised coordinates, laid out [S, N, 3]
    to_grid = torch.tensor([[2.0 / rw, 0.0, 1.0 / rw - 1.0], [0.0, 2.0 / rh, 1.0 / rh - 1.0], [0.0, 0.0, 1.0]],
                           device=c.device, dtype=a.dtype)
    an, bn = (to_grid @ a).T.contiguous(), (to_grid @ b)[:, 0]  # [N, 3], [3]
    P = an[None] / inv_h[:, :, None] + bn  # [S, N, 3]: the pixel's point at each hypothesis
    z = P[..., 2:3]
    grid = P[..., :2] / z.clamp_min(1e-6)  # [S, N, 2]
    mx, my = (k // 2) * 2.0 / rw, (k // 2) * 2.0 / rh  # seen: the whole window inside, in front
    lo_x, hi_x, lo_y, hi_y = 1.0 / rw - 1.0 + mx, 1.0 - 1.0 / rw - mx, 1.0 / rh - 1.0 + my, 1.0 - 1.0 / rh - my
    gx, gy = grid[..., 0], grid[..., 1]
    ok = ((gx >= lo_x) & (gx <= hi_x) & (gy >= lo_y) & (gy <= hi_y) & (z[..., 0] > 1e-6)).reshape(S, h, w)
    g = F.grid_sample(ref.gray[None, None], grid.reshape(1, S * h, w, 2), mode="bilinear", padding_mode="zeros",
                      align_corners=False).reshape(S, h, w)
    mu_r = _box(g, k)
    var_r = (_box(g * g, k) - mu_r * mu_r).clamp_min_(0.0)
    cov = _box(g * c, k) - mu_r * mu_c
    zncc = (cov * torch.rsqrt(var_r * var_c + 1e-8)).clamp_(-1, 1)
    return torch.where(ok, (1.0 - zncc) * 0.5, 1.0), ok


def _winner(joint: torch.Tensor):
    """The winning plane of each pixel of ``joint`` [S, h, w]: (its cost, its index (int64), the costs at
    index - 1 and + 1 (clamped to the planes), the least cost more than two planes away (1 where none)),
    [h, w] each."""
    S = joint.shape[0]
    best, idx = joint.min(0)
    c_lo = joint.gather(0, (idx - 1).clamp_min(0)[None])[0]
    c_hi = joint.gather(0, (idx + 1).clamp_max(S - 1)[None])[0]
    far_from = (torch.arange(S, device=joint.device)[:, None, None] - idx[None]).abs() > 2
    second = torch.where(far_from, joint, 1.0).min(0).values
    return best, idx, c_lo, c_hi, second


def _agreement(cost: torch.Tensor, ok: torch.Tensor, idx: torch.Tensor):
    """One reference's vote ([S, h, w] cost and seen; the joint winner ``idx`` [h, w]): (agree, seen)
    [h, w] bool; it agrees where it sees the winner and its own best plane is within 3 of it (its
    minimum over idx +- 3 is its global minimum)."""
    S = cost.shape[0]
    seen = ok.gather(0, idx[None])[0]
    near_min = torch.stack([cost.gather(0, (idx + o).clamp(0, S - 1)[None])[0] for o in range(-3, 4)]).min(0).values
    return seen & (near_min <= cost.min(0).values), seen


class PlaneSweepStereo(DepthSource):
    """Plane-sweep multi-view stereo against recent keyframes (see the module docstring).

    Args:
        width: working width in pixels (the depth is estimated there and upsampled to the frame).
        planes: depth hypotheses, uniform in inverse depth (at least; see ``max_plane_step``).
        max_plane_step: the most inverse depth (1 / m) between planes: a wider range gets more planes
            (up to 3 x ``planes``).
        references: reference views per frame (the best-scored ones).
        window: ZNCC window (odd, pixels at working resolution).
        history: keyframes kept as candidate references (a fast turn passes many keyframes that see
            little of the current view; older ones may see the side it turns to).
        min_overlap: a reference needs this fraction of the view (a grid at the expected depth) inside it.
        select: ``"coverage"`` (greedy: the references that give the most grid points two well-placed
            views) or ``"score"`` (the best by overlap x parallax; the rule before session 6's last round).
        lone_reference: the multi-view consistency factor of a pixel only one reference sees (no
            cross-check); an agreeing pair gets >= 0.6.
        confidence_min: pixels below this confidence get no depth (the mapper's threshold).
        depth_range: (near, far) metres swept when the map gives none.
        min_baseline_ratio: a reference needs baseline >= this x the expected depth.
        aggregate: box window (planes-wise) over which the joint cost is averaged before the winner is
            taken (0 / 1 = off).
        geo_tolerance: geometric consistency with the depths the references got (relative; 0 = off):
            the confidence is times ``geo_boost`` where the estimate lands within this of some
            reference's depth, times ``geo_penalty`` where references have depth there but none agrees.
        device: torch device of the computation.
        backend: ``"auto"`` (numba kernels for the cost volume and the box filters on CPU, torch
            elsewhere), ``"numba"`` (CPU only) or ``"torch"`` (the reference); they agree to float32 rounding.
    """

    name = "mvs"
    needs_depth = False
    uses_references = True

    def __init__(self, width: int = 160, planes: int = 24, references: int = 5, window: int = 7,
                 history: int = 32, confidence_min: float = 0.1, depth_range: tuple[float, float] = (0.3, 8.0),
                 min_baseline_ratio: float = 0.01, aggregate: int = 9, geo_tolerance: float = 0.1,
                 geo_boost: float = 1.5, geo_penalty: float = 0.3, max_plane_step: float = 0.05, device="cpu",
                 backend: str = "auto", min_overlap: float = 0.5, select: str = "coverage",
                 lone_reference: float = 0.5):
        self.width, self.planes, self.references, self.window = int(width), int(planes), int(references), int(window)
        self.confidence_min = float(confidence_min)
        self.depth_range = (float(depth_range[0]), float(depth_range[1]))
        self.min_baseline_ratio = float(min_baseline_ratio)
        self.min_overlap = float(min_overlap)
        self.lone_reference = float(lone_reference)
        if select not in ("coverage", "score"):
            raise ConfigError("select", f"got {select!r}, expected 'coverage' or 'score'")
        self.select = select
        self.aggregate = int(aggregate)
        self.max_plane_step = float(max_plane_step)
        self.geo_tolerance, self.geo_boost, self.geo_penalty = float(geo_tolerance), float(geo_boost), float(geo_penalty)
        self.device = torch.device(device)
        self.backend = resolve_backend(backend, self.device)  # ConfigError: unknown, or "numba" off the CPU
        self.views: deque[StereoView] = deque(maxlen=int(history))

    # ------------------------------------------------------------------ references
    def view_of(self, frame) -> StereoView:
        gray, K = working_gray(frame.rgb, frame.intrinsics, self.width, self.device, self.backend)
        return StereoView(gray, frame.pose.double().clone(), K)

    def observe(self, frame, estimate=None) -> None:
        view = self.view_of(frame)
        if estimate is not None and not estimate.reference_only and estimate.depth is not None:
            d = estimate.depth.to(self.device, torch.float32)[None, None]
            view.depth = F.interpolate(d, size=tuple(view.gray.shape), mode="nearest")[0, 0]
        self.views.append(view)

    def select_references(self, pose: torch.Tensor, K: Intrinsics, h: int, w: int, depth: float) -> list[StereoView]:
        """Up to ``references`` kept views for a camera at ``pose``, chosen for what they see of it.

        A 7 x 7 grid of the view's pixels is put at ``depth``; a kept view is a candidate when its
        baseline is >= ``min_baseline_ratio`` x ``depth`` and >= ``min_overlap`` of the grid lands
        inside it. Its weight is its parallax: baseline / depth, full at 8 %, penalised beyond 30 %.
        ``select`` "coverage": greedy, each step takes the candidate that adds the most weight to grid
        points seen by fewer than two chosen views (two: the multi-view check needs a pair), so that
        when the camera turns, the views that see the side it turns to are chosen beside the ones that
        see the most of it; once every point has two, the rest by overlap x weight. "score": the best
        by overlap x weight only."""
        # numpy: tens of views of 4 x 4 algebra, where torch's per-op overhead is most of the time
        g = 7
        gu, gv = np.meshgrid(np.linspace(0, w - 1, g, dtype=np.float32), np.linspace(0, h - 1, g, dtype=np.float32))
        pts = np.stack([(gu - np.float32(K.cx)) / np.float32(K.fx), (gv - np.float32(K.cy)) / np.float32(K.fy),
                        np.ones_like(gu)]).reshape(3, -1).astype(np.float64) * depth
        cur = pose.double().cpu().numpy()
        views, masks, weights = [], [], []
        for view in self.views:
            vp = view.pose.cpu().numpy()
            baseline = float(np.linalg.norm(vp[:3, 3] - cur[:3, 3]))
            ratio = baseline / depth
            if ratio < self.min_baseline_ratio:
                continue
            rel = np.linalg.inv(vp) @ cur  # current camera -> reference camera; K_r R, K_r t in float32 as _relative
            Kr = view.K.matrix().numpy()
            A = (Kr @ rel[:3, :3]).astype(np.float32).astype(np.float64)
            B = (Kr @ rel[:3, 3]).astype(np.float32).astype(np.float64)
            p = A @ pts + B[:, None]
            z = p[2]
            vh, vw = view.gray.shape
            with np.errstate(divide="ignore", invalid="ignore"):
                u, v = p[0] / z, p[1] / z
                inside = (z > 1e-6) & (u > -0.5) & (u < vw - 0.5) & (v > -0.5) & (v < vh - 0.5)
            if inside.mean() < self.min_overlap:
                continue
            views.append(view)
            masks.append(inside)
            weights.append(max(min(ratio / 0.08, 1.0) * min(1.0, 0.3 / max(ratio, 1e-9)), 1e-9))
        if not views:
            return []
        seen = np.stack(masks).astype(np.float64)  # [V, g * g]
        wt = np.asarray(weights)
        if self.select == "score":
            order = np.argsort(-(seen.mean(1) * wt), kind="stable")[: self.references]
            return [views[i] for i in order]
        chosen: list[int] = []
        best = np.zeros((2, seen.shape[1]))  # the second-largest and largest weight seeing each grid point
        for _ in range(min(self.references, len(views))):
            # what each candidate adds: its weight over the second-best one's, point by point
            gain = (seen * np.maximum(wt[:, None] - best[0][None], 0.0)).sum(1)
            gain[chosen] = -1.0
            i = int(np.argmax(gain))
            if gain[i] <= 0:  # nothing more to cover: the rest by overlap x weight (more views, less noise)
                gain = seen.mean(1) * wt
                gain[chosen] = -1.0
                i = int(np.argmax(gain))
            chosen.append(i)
            col = seen[i] * wt[i]
            best = np.sort(np.vstack([best, col[None]]), axis=0)[-2:]
        return [views[i] for i in chosen]

    def plane_count(self, near: float, far: float) -> int:
        """Planes swept over (near, far): ``planes``, more where the range is wide (the default range
        before the map has one) so that planes are at most ``max_plane_step`` apart in inverse depth,
        at most 3 x ``planes``."""
        need = int(math.ceil((1.0 / near - 1.0 / far) / self.max_plane_step))
        return max(self.planes, min(need, 3 * self.planes))

    # ------------------------------------------------------------------ estimate
    def estimate(self, frame, depth_range=None) -> DepthEstimate:
        H, W = frame.height, frame.width
        near, far = depth_range if depth_range is not None else self.depth_range
        gray, K = working_gray(frame.rgb, frame.intrinsics, self.width, self.device, self.backend)
        h, w = gray.shape
        refs = self.select_references(frame.pose, K, h, w, (near * far) ** 0.5)
        if not refs:
            zeros = torch.zeros(H, W, dtype=torch.float32)
            return DepthEstimate(zeros, zeros.clone(), True, REFERENCE_ONLY_NOTE, {"references": 0, "coverage": 0.0})
        depth, conf = self.sweep(gray, frame.pose, K, refs, near, far)   # [h, w] each
        depth, conf = upsample_depth(depth, conf, H, W, self.backend)
        keep = conf >= self.confidence_min
        depth = torch.where(keep, depth, torch.zeros_like(depth)).cpu()
        conf = torch.where(keep, conf, torch.zeros_like(conf)).cpu()
        return DepthEstimate(depth, conf, stats={"references": len(refs), "coverage": float(keep.float().mean())})

    def sweep(self, gray: torch.Tensor, pose: torch.Tensor, K: Intrinsics, refs: list[StereoView],
              near: float, far: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Plane sweep of ``gray`` ([h, w] float32) against ``refs`` -> (depth [h, w], confidence [h, w]),
        before the confidence threshold (depth 0 where no plane could be chosen)."""
        dev, k, D = self.device, self.window, self.plane_count(near, far)
        h, w = gray.shape
        inv = torch.linspace(1.0 / near, 1.0 / far, D, device=dev, dtype=torch.float32)  # [D]
        step = float(inv[0] - inv[1])
        rays = _rays(K, h, w, dev)  # [3, N]
        numba = self.backend == "numba"
        box = box_numba if numba else _box
        c = gray[None, None]
        mu_c = box(c, k)
        var_c = (box(c * c, k) - mu_c * mu_c).clamp_min(0.0)  # [1, 1, h, w]
        cost_sum = torch.zeros(D, h, w, device=dev)
        count = torch.zeros(D, h, w, device=dev)
        costs, valids, projections = [], [], []
        planes = inv[:, None].expand(D, h * w)
        for ref in refs:
            A, B = _relative(ref.pose, pose, ref.K, dev)
            a, b = A @ rays, B[:, None]  # [3, N], [3, 1]
            if numba:  # adds to cost_sum / count itself
                cost, ok = zncc_cost_numba(c[0, 0], mu_c[0, 0], var_c[0, 0], ref.gray, a, b, 1.0 / inv, k,
                                           cost_sum, count)
            else:
                cost, ok = _zncc_cost(c[0, 0], mu_c[0, 0], var_c[0, 0], ref, a, b, planes, k)
                cost_sum += cost * ok
                count += ok
            costs.append(cost)
            valids.append(ok)
            projections.append((a, b))
        if numba:
            joint = joint_numba(cost_sum, count)
        else:
            joint = torch.where(count > 0, cost_sum / count.clamp_min(1), 1.0)  # [D, h, w]
        if self.aggregate > 1:  # cost aggregation: a wider support where the texture is weak
            joint = box(joint, self.aggregate)

        best, idx, c_lo, c_hi, second = (winner_numba if numba else _winner)(joint)  # [h, w] each
        curv = c_lo - 2 * best + c_hi
        offset = torch.where(curv > 1e-6, 0.5 * (c_lo - c_hi) / curv.clamp_min(1e-6), torch.zeros_like(best))
        offset = offset.clamp(-0.5, 0.5)
        inv_est = inv[idx] - offset * step    # inverse depth falls with the plane index
        depth = 1.0 / inv_est.clamp_min(1e-6)

        # confidence terms, each in [0, 1]
        match = ((1.0 - 2.0 * best) - 0.3).div(0.5).clamp(0, 1)                    # winner ZNCC 0.3 -> 0, 0.8 -> 1
        unique = ((second - best) / 0.08).clamp(0, 1)
        texture = (var_c[0, 0].sqrt() / 0.02).clamp(0, 1)
        interior = ((idx > 0) & (idx < D - 1)).float()                                 # not clipped at the range
        # multi-view consistency: a reference agrees when its own best plane is within 3 of the joint one
        # (its minimum over idx +- 3 is its global minimum)
        agree = torch.zeros(h, w, dtype=torch.int64, device=dev)
        n_valid = torch.zeros_like(agree)
        for cost, ok in zip(costs, valids):
            agrees, seen = (agreement_numba if numba else _agreement)(cost, ok, idx)
            agree += agrees.long()
            n_valid += seen.long()
        # two or more agreeing references: trusted (more so the larger their share); a pixel only one
        # reference sees has no check: ``lone_reference``, under any agreeing pair's 0.6
        consistency = torch.where(agree >= 2, 0.6 + 0.4 * agree / n_valid.clamp_min(1),
                                  torch.where((agree == 1) & (n_valid == 1), self.lone_reference, 0.1)).to(best.dtype)
        consistency = torch.where(n_valid > 0, consistency, torch.zeros_like(consistency))
        shift = torch.zeros_like(best).reshape(-1)
        for a, b in projections:  # pixels moved in each reference by a +-5 % depth change at the estimate
            d = depth.reshape(-1)
            p1, p2 = a * (0.95 * d) + b, a * (1.05 * d) + b
            z1, z2 = p1[2].clamp_min(1e-6), p2[2].clamp_min(1e-6)
            s = torch.sqrt((p1[0] / z1 - p2[0] / z2) ** 2 + (p1[1] / z1 - p2[1] / z2) ** 2)
            shift = torch.maximum(shift, s)
        parallax = (shift.reshape(h, w) / 0.5).clamp(0, 1)  # a 10 % depth step moves >= 0.5 px: measurable
        conf = match * unique * texture * interior * consistency * parallax
        if self.geo_tolerance > 0:
            conf = (conf * self.geometric(depth, refs, projections)).clamp(0, 1)
        conf = torch.where(torch.isfinite(conf) & torch.isfinite(depth), conf, torch.zeros_like(conf))
        depth = torch.where(conf > 0, depth, torch.zeros_like(depth))
        return depth, conf

    def geometric(self, depth: torch.Tensor, refs: list[StereoView], projections) -> torch.Tensor:
        """[h, w] confidence factor from the depths the references got: ``geo_boost`` where the estimate,
        moved into some reference, lands within ``geo_tolerance`` (relative) of that reference's depth;
        ``geo_penalty`` where references have depth there but none agrees; 1 without any."""
        h, w = depth.shape
        d = depth.reshape(-1)
        agree = torch.zeros(h * w, dtype=torch.bool, device=d.device)
        checked = torch.zeros_like(agree)
        for ref, (a, b) in zip(refs, projections):
            if ref.depth is None:
                continue
            X = a * d + b  # [3, N]: (u z, v z, z) in the reference
            z = X[2].clamp_min(1e-6)
            rh, rw = ref.depth.shape
            grid = torch.stack([(X[0] / z + 0.5) * (2.0 / rw) - 1.0, (X[1] / z + 0.5) * (2.0 / rh) - 1.0], -1)
            dr = F.grid_sample(ref.depth[None, None], grid.reshape(1, 1, -1, 2), mode="nearest",
                               padding_mode="zeros", align_corners=False).reshape(-1)
            has = (dr > 0) & (X[2] > 1e-6)
            checked |= has
            agree |= has & ((dr - z).abs() <= self.geo_tolerance * z)
        factor = torch.where(agree, self.geo_boost, torch.where(checked, self.geo_penalty, 1.0))
        return factor.reshape(h, w).clamp(0, None)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {"views": [{"gray": v.gray.cpu().clone(), "pose": v.pose.clone(), "K": [v.K.fx, v.K.fy, v.K.cx, v.K.cy],
                           "depth": None if v.depth is None else v.depth.cpu().clone()} for v in self.views]}

    def load_state_dict(self, state: dict) -> None:
        self.views.clear()
        for v in state.get("views", []):
            depth = v.get("depth")  # absent in states saved before the geometric check
            self.views.append(StereoView(v["gray"].to(self.device, torch.float32), v["pose"].double(),
                                         Intrinsics(*[float(x) for x in v["K"]]),
                                         None if depth is None else depth.to(self.device, torch.float32)))


def upsample_depth(depth: torch.Tensor, conf: torch.Tensor, H: int, W: int,
                   backend: str = "torch") -> tuple[torch.Tensor, torch.Tensor]:
    """Working-resolution depth / confidence ([h, w]) to the frame's [H, W]: bilinear where all four
    source pixels have depth, none elsewhere (no flying pixels across depth edges). ``backend``
    "numba": one pass (CPU tensors)."""
    if tuple(depth.shape) == (H, W):
        return depth, conf
    if backend == "numba" and depth.device.type == "cpu":
        return upsample_numba(depth, conf, H, W)
    valid = (depth > 0).float()[None, None]
    up = lambda x: F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False)[0, 0]  # noqa: E731
    inv = up((torch.where(depth > 0, 1.0 / depth.clamp_min(1e-6), torch.zeros_like(depth)))[None, None])
    cover = up(valid)
    full = cover > 0.999
    d = torch.where(full, 1.0 / inv.clamp_min(1e-6), torch.zeros_like(inv))
    c = torch.where(full, up(conf[None, None]), torch.zeros_like(inv))
    return d, c



def warm_up_kernels() -> None:
    """Run the stereo once on a small synthetic colour pair (CPU, "auto" backend) so that its numba
    kernels are compiled, or loaded from numba's cache, before a colour-only stream needs them (a
    first compile takes seconds: 20 s on a loaded 2-core box). Changes no state outside the call."""
    from ..frame import Frame

    gen = torch.Generator().manual_seed(0)
    H, W = 48, 64
    rgb = (torch.rand(H // 4, W // 4, 3, generator=gen) * 255).to(torch.uint8)
    rgb = rgb.repeat_interleave(4, 0).repeat_interleave(4, 1).contiguous()  # texture at 4 px
    K = Intrinsics(60.0, 60.0, W / 2 - 0.5, H / 2 - 0.5)
    poses = []
    for x in (0.0, 0.1):
        pose = torch.eye(4, dtype=torch.float64)
        pose[0, 3] = x
        poses.append(pose)
    stereo = PlaneSweepStereo(width=W // 2, planes=8, references=1)  # upsampled to the frame: every kernel
    stereo.observe(Frame(rgb, None, K, poses[0]))
    stereo.estimate(Frame(rgb, None, K, poses[1]), (1.0, 3.0))
