"""``mvs``: training-free multi-view stereo from the stream's own keyframes (plane sweep, ZNCC).

FreeSplat++ predicts the depth of a frame by plane-sweep stereo against nearby views with a trained
network (supp. A "Local gaussian triplets"); its weights are not available offline, so this is the
classical, training-free counterpart of the same idea:

1. reference views: the recent keyframes, scored by baseline (relative to the expected depth) and
   by overlap (how much of the current view they see at that depth); too small a baseline or too
   little overlap is no reference;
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
   pure rotation and tiny baselines give ~0 here) and multi-view consistency (every reference's own
   winner within two planes of the joint one).

Poses are metric, so the depth is metric. Everything is torch on the map's device (CPU tested).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..frame import Intrinsics
from .base import DepthEstimate, DepthSource

REFERENCE_ONLY_NOTE = ("reference only: no earlier keyframe with enough baseline and overlap to match against; "
                       "the frame is kept as a stereo reference and adds no Gaussians")


@dataclass
class StereoView:
    """A keyframe kept as a stereo reference (working resolution)."""

    gray: torch.Tensor      # [h, w] float32 in [0, 1]
    pose: torch.Tensor      # [4, 4] float64 camera-to-world
    K: Intrinsics           # intrinsics of ``gray``


def working_gray(rgb: torch.Tensor, K: Intrinsics, width: int, device) -> tuple[torch.Tensor, Intrinsics]:
    """Luma of ``rgb`` ([H, W, 3] uint8) area-resized to ``width`` columns -> ([h, w] float32, intrinsics)."""
    H, W = int(rgb.shape[0]), int(rgb.shape[1])
    w = max(8, min(int(width), W))
    h = max(8, min(H, round(H * w / W)))
    x = rgb.to(device).permute(2, 0, 1)[None].float() / 255.0
    luma = (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2])[:, None]  # [1, 1, H, W]
    if (h, w) != (H, W):
        luma = F.interpolate(luma, size=(h, w), mode="area")
    return luma[0, 0].contiguous(), K.scaled(w / W, h / H)


def _box1(x: torch.Tensor, k: int, dim: int) -> torch.Tensor:
    """Mean over a window of k along ``dim`` (-1 or -2) by cumulative sums; at the borders, of the pixels inside."""
    n, p = x.shape[dim], k // 2
    pad = (p + 1, p) if dim == -1 else (0, 0, p + 1, p)
    c = F.pad(x, pad).cumsum(dim)  # a leading 0, then the padded running sum
    s = c.narrow(dim, k, n) - c.narrow(dim, 0, n)
    i = torch.arange(n, device=x.device)
    count = ((i + p + 1).clamp_max(n) - (i - p).clamp_min(0)).to(x.dtype)
    return s / (count if dim == -1 else count[:, None])


def _box(x: torch.Tensor, k: int) -> torch.Tensor:
    """Mean over a k x k window (separable box filter; borders average the pixels inside). x: [B, 1, h, w]."""
    return _box1(_box1(x, k, -1), k, -2)


def reference_stats(gray: torch.Tensor, k: int) -> torch.Tensor:
    """[1, 2, h, w]: the image and 1 where its whole k x k window is inside."""
    g = gray[None, None]
    m = k // 2
    inside = torch.zeros_like(g)
    inside[..., m:g.shape[-2] - m, m:g.shape[-1] - m] = 1.0
    return torch.cat([g, inside], 1)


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


class PlaneSweepStereo(DepthSource):
    """Plane-sweep multi-view stereo against recent keyframes (see the module docstring).

    Args:
        width: working width in pixels (the depth is estimated there and upsampled to the frame).
        planes: depth hypotheses, uniform in inverse depth.
        references: reference views per frame (the best-scored ones).
        window: ZNCC window (odd, pixels at working resolution).
        history: keyframes kept as candidate references.
        confidence_min: pixels below this confidence get no depth (the mapper's threshold).
        depth_range: (near, far) metres swept when the map gives none.
        min_baseline_ratio: a reference needs baseline >= this x the expected depth.
        aggregate: box window (planes-wise) over which the joint cost is averaged before the winner is
            taken (0 / 1 = off); 5 widened the coverage on 7-Scenes at the same error (bench/depth.py).
        device: torch device of the computation.
    """

    name = "mvs"
    needs_depth = False
    uses_references = True

    def __init__(self, width: int = 160, planes: int = 64, references: int = 2, window: int = 7,
                 history: int = 8, confidence_min: float = 0.3, depth_range: tuple[float, float] = (0.3, 8.0),
                 min_baseline_ratio: float = 0.01, aggregate: int = 5, device="cpu"):
        self.width, self.planes, self.references, self.window = int(width), int(planes), int(references), int(window)
        self.confidence_min = float(confidence_min)
        self.depth_range = (float(depth_range[0]), float(depth_range[1]))
        self.min_baseline_ratio = float(min_baseline_ratio)
        self.aggregate = int(aggregate)
        self.device = torch.device(device)
        self.views: deque[StereoView] = deque(maxlen=int(history))

    # ------------------------------------------------------------------ references
    def view_of(self, frame) -> StereoView:
        gray, K = working_gray(frame.rgb, frame.intrinsics, self.width, self.device)
        return StereoView(gray, frame.pose.double().clone(), K)

    def observe(self, frame, estimate=None) -> None:
        self.views.append(self.view_of(frame))

    def select_references(self, pose: torch.Tensor, K: Intrinsics, h: int, w: int, depth: float) -> list[StereoView]:
        """The best ``references`` kept views for a camera at ``pose``: baseline >= min_baseline_ratio x
        ``depth`` and >= half of a 5 x 5 grid of the view's pixels (at ``depth``) inside the reference;
        scored by overlap x parallax (baseline / depth, saturating at 8 %, penalised beyond 30 %)."""
        grid_v, grid_u = torch.meshgrid(torch.linspace(0, h - 1, 5), torch.linspace(0, w - 1, 5), indexing="ij")
        pts = torch.stack([(grid_u - K.cx) / K.fx, (grid_v - K.cy) / K.fy, torch.ones_like(grid_u)]).reshape(3, -1)
        pts = pts.double() * depth
        scored = []
        for view in self.views:
            baseline = float((view.pose[:3, 3] - pose[:3, 3].double()).norm())
            ratio = baseline / depth
            if ratio < self.min_baseline_ratio:
                continue
            A, B = _relative(view.pose, pose, view.K, "cpu")
            p = A.double() @ pts + B.double()[:, None]
            z = p[2]
            vh, vw = view.gray.shape
            inside = (z > 1e-6) & (p[0] / z > -0.5) & (p[0] / z < vw - 0.5) & (p[1] / z > -0.5) & (p[1] / z < vh - 0.5)
            overlap = float(inside.double().mean())
            if overlap < 0.5:
                continue
            parallax = min(ratio / 0.08, 1.0) * min(1.0, 0.3 / max(ratio, 1e-9))
            scored.append((overlap * max(parallax, 1e-9), view))
        scored.sort(key=lambda s: -s[0])
        return [v for _, v in scored[: self.references]]

    # ------------------------------------------------------------------ estimate
    def estimate(self, frame, depth_range=None) -> DepthEstimate:
        H, W = frame.height, frame.width
        near, far = depth_range if depth_range is not None else self.depth_range
        gray, K = working_gray(frame.rgb, frame.intrinsics, self.width, self.device)
        h, w = gray.shape
        refs = self.select_references(frame.pose, K, h, w, (near * far) ** 0.5)
        if not refs:
            zeros = torch.zeros(H, W, dtype=torch.float32)
            return DepthEstimate(zeros, zeros.clone(), True, REFERENCE_ONLY_NOTE, {"references": 0, "coverage": 0.0})
        depth, conf = self.sweep(gray, frame.pose, K, refs, near, far)   # [h, w] each
        depth, conf = upsample_depth(depth, conf, H, W)
        keep = conf >= self.confidence_min
        depth = torch.where(keep, depth, torch.zeros_like(depth)).cpu()
        conf = torch.where(keep, conf, torch.zeros_like(conf)).cpu()
        return DepthEstimate(depth, conf, stats={"references": len(refs), "coverage": float(keep.float().mean())})

    def sweep(self, gray: torch.Tensor, pose: torch.Tensor, K: Intrinsics, refs: list[StereoView],
              near: float, far: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Plane sweep of ``gray`` ([h, w] float32) against ``refs`` -> (depth [h, w], confidence [h, w]),
        before the confidence threshold (depth 0 where no plane could be chosen)."""
        dev, k, D = self.device, self.window, self.planes
        h, w = gray.shape
        inv = torch.linspace(1.0 / near, 1.0 / far, D, device=dev, dtype=torch.float32)  # [D]
        step = float(inv[0] - inv[1])
        rays = _rays(K, h, w, dev)  # [3, N]
        c = gray[None, None]
        mu_c = _box(c, k)
        var_c = (_box(c * c, k) - mu_c * mu_c).clamp_min(0.0)  # [1, 1, h, w]
        costs, valids, projections = [], [], []
        for ref in refs:
            A, B = _relative(ref.pose, pose, ref.K, dev)
            a, b = A @ rays, B[:, None]  # [3, N], [3, 1]
            P = a[None] / inv[:, None, None] + b[None]  # [D, 3, N]: the pixel's point at each plane
            z = P[:, 2:3].clamp_min(1e-6)
            rh, rw = ref.gray.shape
            scale = torch.tensor([2.0 / rw, 2.0 / rh], device=dev)
            grid = ((P[:, :2] / z).transpose(1, 2) + 0.5) * scale - 1.0  # [D, N, 2] normalised (x, y)
            # one warp of two channels: the reference and a mask of the pixels whose whole window lies in
            # it (zero padding: outside -> 0)
            warped = F.grid_sample(reference_stats(ref.gray, k), grid.reshape(1, D * h, w, 2), mode="bilinear",
                                   padding_mode="zeros", align_corners=False).reshape(2, D, 1, h, w)
            g, inside = warped
            mu_r = _box(g, k)
            var_r = (_box(g * g, k) - mu_r * mu_r).clamp_min(0.0)
            cov = _box(g * c, k) - mu_r * mu_c
            zncc = (cov / torch.sqrt(var_r * var_c + 1e-8)).clamp(-1, 1)
            ok = (inside > 0.99) & (P[:, 2] > 1e-6).reshape(D, 1, h, w)
            costs.append(((1.0 - zncc) * 0.5)[:, 0])
            valids.append(ok[:, 0])
            projections.append((a, b))
        cost = torch.stack(costs)             # [R, D, h, w] in [0, 1]
        valid = torch.stack(valids)           # [R, D, h, w]
        count = valid.sum(0)                  # [D, h, w]
        joint = torch.where(count > 0, (cost * valid).sum(0) / count.clamp_min(1), torch.ones_like(count, dtype=cost.dtype))
        if self.aggregate > 1:  # cost aggregation: a wider support where the texture is weak
            joint = _box(joint[:, None], self.aggregate)[:, 0]

        best, idx = joint.min(0)              # [h, w]
        lo, hi = (idx - 1).clamp_min(0), (idx + 1).clamp_max(D - 1)
        c_lo, c_hi = joint.gather(0, lo[None])[0], joint.gather(0, hi[None])[0]
        curv = c_lo - 2 * best + c_hi
        offset = torch.where(curv > 1e-6, 0.5 * (c_lo - c_hi) / curv.clamp_min(1e-6), torch.zeros_like(best))
        offset = offset.clamp(-0.5, 0.5)
        inv_est = inv[idx] - offset * step    # inverse depth falls with the plane index
        depth = 1.0 / inv_est.clamp_min(1e-6)

        # confidence terms, each in [0, 1]
        match = ((1.0 - 2.0 * best) - 0.3).div(0.5).clamp(0, 1)                    # winner ZNCC 0.3 -> 0, 0.8 -> 1
        planes_i = torch.arange(D, device=dev)[:, None, None]
        far_from = (planes_i - idx[None]).abs() > 2
        second = torch.where(far_from, joint, torch.ones_like(joint)).min(0).values
        unique = ((second - best) / 0.08).clamp(0, 1)
        texture = (var_c[0, 0].sqrt() / 0.02).clamp(0, 1)
        interior = ((idx > 0) & (idx < D - 1)).float()                                 # not clipped at the range
        n_ok = valid.gather(1, idx[None, None].expand(len(refs), 1, h, w))[:, 0]        # [R, h, w]
        own = torch.where(valid, cost, torch.ones_like(cost)).argmin(1)                # [R, h, w]
        agree = (((own - idx[None]).abs() <= 3) & n_ok).sum(0)                       # references that agree
        n_valid = n_ok.sum(0)
        # two or more agreeing references: trusted (more so the larger their share); one reference alone: 0.7
        consistency = torch.where(agree >= 2, 0.6 + 0.4 * agree / n_valid.clamp_min(1),
                                  torch.where((agree == 1) & (n_valid == 1), 0.7, 0.1)).to(best.dtype)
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
        conf = torch.where(torch.isfinite(conf) & torch.isfinite(depth), conf, torch.zeros_like(conf))
        depth = torch.where(conf > 0, depth, torch.zeros_like(depth))
        return depth, conf

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {"views": [{"gray": v.gray.cpu().clone(), "pose": v.pose.clone(),
                           "K": [v.K.fx, v.K.fy, v.K.cx, v.K.cy]} for v in self.views]}

    def load_state_dict(self, state: dict) -> None:
        self.views.clear()
        for v in state.get("views", []):
            self.views.append(StereoView(v["gray"].to(self.device, torch.float32), v["pose"].double(),
                                         Intrinsics(*[float(x) for x in v["K"]])))


def upsample_depth(depth: torch.Tensor, conf: torch.Tensor, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Working-resolution depth / confidence ([h, w]) to the frame's [H, W]: bilinear where all four
    source pixels have depth, none elsewhere (no flying pixels across depth edges)."""
    if tuple(depth.shape) == (H, W):
        return depth, conf
    valid = (depth > 0).float()[None, None]
    up = lambda x: F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False)[0, 0]  # noqa: E731
    inv = up((torch.where(depth > 0, 1.0 / depth.clamp_min(1e-6), torch.zeros_like(depth)))[None, None])
    cover = up(valid)
    full = cover > 0.999
    d = torch.where(full, 1.0 / inv.clamp_min(1e-6), torch.zeros_like(inv))
    c = torch.where(full, up(conf[None, None]), torch.zeros_like(inv))
    return d, c
