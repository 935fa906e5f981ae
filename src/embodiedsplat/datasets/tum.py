"""TUM RGB-D benchmark layout: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` with timestamps.

Each colour image is associated with the depth image and the ground-truth pose nearest in time
(within ``max_dt`` seconds; the pose is linearly interpolated, rotation by slerp, between the two
bracketing ground-truth samples). Poses are ``tx ty tz qx qy qz qw`` camera-to-world; depth is uint16
with 5000 units per metre. Intrinsics default to the ROS defaults or the calibrated freiburg1/2/3
values when the folder name says which sensor.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import FrameError
from ..frame import Frame, Intrinsics
from .base import SequenceDataset, load_rgb, load_uint16, require_dir

TUM_INTRINSICS = {
    "freiburg1": Intrinsics(517.3, 516.5, 318.6, 255.3),
    "freiburg2": Intrinsics(520.9, 521.0, 325.1, 249.7),
    "freiburg3": Intrinsics(535.4, 539.2, 320.1, 247.6),
    "default": Intrinsics(525.0, 525.0, 319.5, 239.5),
}


def is_tum(root: Path) -> bool:
    root = Path(root)
    return all((root / f).is_file() for f in ("rgb.txt", "depth.txt", "groundtruth.txt"))


def read_tum_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """``timestamp value...`` lines (``#`` comments) -> ([N] float64 timestamps, [N] rest of line)."""
    stamps, rest = [], []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split(None, 1)
        stamps.append(float(parts[0]))
        rest.append(parts[1] if len(parts) > 1 else "")
    return np.asarray(stamps, dtype=np.float64), rest


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """[N, 4] quaternions (x, y, z, w) -> [N, 3, 3] rotation matrices."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=1).reshape(-1, 3, 3)


def _slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Row-wise slerp of [N, 4] unit quaternions at [N] fractions."""
    dot = (q0 * q1).sum(1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot).clip(max=1.0)
    theta = np.arccos(dot)
    small = theta < 1e-6
    s = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1 - t, np.sin((1 - t) * theta) / s)
    w1 = np.where(small, t, np.sin(t * theta) / s)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _nearest(sorted_stamps: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    j = np.searchsorted(sorted_stamps, query).clip(1, len(sorted_stamps) - 1)
    left, right = sorted_stamps[j - 1], sorted_stamps[j]
    j = np.where(np.abs(query - left) <= np.abs(right - query), j - 1, j)
    if len(sorted_stamps) == 1:
        j = np.zeros_like(j)
    return j, np.abs(sorted_stamps[j] - query)


class TUMDataset(SequenceDataset):
    """Frames of a TUM RGB-D sequence (e.g. ``rgbd_dataset_freiburg1_desk``), one per associated colour image.

    Args:
        root: the sequence folder.
        intrinsics: overrides the sensor defaults.
        max_dt: association tolerance (s) for depth and pose (TUM's ``associate.py`` uses 0.02).
        depth_scale: raw units per metre (5000).
        step, max_frames: subsampling of the associated frames.

    Attributes:
        unmatched: colour timestamps dropped for lack of depth or pose within ``max_dt``.
    """

    def __init__(
        self, root: str | os.PathLike, intrinsics: Intrinsics | None = None, max_dt: float = 0.02,
        depth_scale: float = 5000.0, step: int = 1, max_frames: int | None = None,
    ):
        self.root = require_dir(Path(root), "TUM RGB-D sequence")
        if not is_tum(self.root):
            raise FrameError("dataset", f"{self.root} lacks rgb.txt, depth.txt or groundtruth.txt (TUM layout)")
        if intrinsics is None:
            key = next((k for k in TUM_INTRINSICS if k in self.root.name), "default")
            intrinsics = TUM_INTRINSICS[key]
        self.intrinsics = intrinsics
        self.depth_scale = depth_scale
        t_rgb, f_rgb = read_tum_list(self.root / "rgb.txt")
        t_dep, f_dep = read_tum_list(self.root / "depth.txt")
        t_gt, v_gt = read_tum_list(self.root / "groundtruth.txt")
        if not len(t_rgb) or not len(t_dep) or not len(t_gt):
            raise FrameError("dataset", f"{self.root}: rgb.txt, depth.txt and groundtruth.txt must list entries")
        gt = np.asarray([[float(x) for x in v.split()] for v in v_gt], dtype=np.float64)
        if gt.shape[1] != 7:
            raise FrameError("groundtruth.txt", f"got {gt.shape[1]} values per line, expected tx ty tz qx qy qz qw")
        finite = np.isfinite(gt).all(1)
        t_gt, gt = t_gt[finite], gt[finite]
        o_dep, o_gt = np.argsort(t_dep), np.argsort(t_gt)
        t_dep, t_gt, gt = t_dep[o_dep], t_gt[o_gt], gt[o_gt]
        f_dep = [f_dep[i] for i in o_dep]
        jd, dd = _nearest(t_dep, t_rgb)
        jg, dg = _nearest(t_gt, t_rgb)
        keep = (dd <= max_dt) & (dg <= max_dt)
        self.unmatched = [float(t) for t in t_rgb[~keep]]
        sel = np.nonzero(keep)[0][::step]
        if max_frames is not None:
            sel = sel[:max_frames]
        if not len(sel):
            raise FrameError("dataset", f"no colour image of {self.root} has depth and a pose within {max_dt} s")
        t = t_rgb[sel]
        # interpolate between the bracketing samples when they are close; else take the nearest
        k = np.searchsorted(t_gt, t, side="right")
        k0, k1 = (k - 1).clip(0, len(t_gt) - 1), k.clip(0, len(t_gt) - 1)
        span = t_gt[k1] - t_gt[k0]
        bracket = (k0 != k1) & (span <= 2 * max_dt) & (t_gt[k0] <= t) & (t <= t_gt[k1])
        k0 = np.where(bracket, k0, jg[sel])
        k1 = np.where(bracket, k1, jg[sel])
        frac = np.where(bracket, (t - t_gt[k0]) / np.where(bracket, span, 1.0), 0.0).clip(0, 1)
        trans = gt[k0, :3] * (1 - frac[:, None]) + gt[k1, :3] * frac[:, None]
        quat = _slerp(gt[k0, 3:], gt[k1, 3:], frac)
        poses = np.tile(np.eye(4), (len(sel), 1, 1))
        poses[:, :3, :3] = quat_to_matrix(quat)
        poses[:, :3, 3] = trans
        self._poses = poses
        self.timestamps = t_rgb[sel]
        self._rgb = [self.root / f_rgb[i].split()[0] for i in sel]
        self._depth = [self.root / f_dep[jd[i]].split()[0] for i in sel]

    def __len__(self) -> int:
        return len(self._rgb)

    def _load(self, i: int) -> Frame:
        raw = load_uint16(self._depth[i])
        rgb = load_rgb(self._rgb[i], (raw.shape[1], raw.shape[0]))
        return Frame.from_uint16_depth(
            rgb, raw, self.intrinsics, self._poses[i], scale=self.depth_scale, timestamp=float(self.timestamps[i])
        )
