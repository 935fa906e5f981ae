"""Replica as rendered for iMAP / NICE-SLAM: ``results/frameNNNNNN.jpg``, ``results/depthNNNNNN.png``, ``traj.txt``.

``traj.txt`` holds one camera-to-world pose per line as 16 row-major numbers. Depth PNGs are uint16 with
``depth_scale`` units per metre (NICE-SLAM's ``png_depth_scale: 6553.5``). The camera is not stored per
scene; it comes from ``cam_params.json`` (in the scene folder or its parent, as shipped with the
Replica renders) or the NICE-SLAM defaults (1200x680, fx = fy = 600, cx = 599.5, cy = 339.5).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from ..errors import FrameError
from ..frame import Frame, Intrinsics
from .base import SequenceDataset, load_rgb, load_uint16, pose_is_valid, require_dir

_RGB_RE = re.compile(r"^frame(\d+)\.(jpg|png)$")
REPLICA_INTRINSICS = Intrinsics(600.0, 600.0, 599.5, 339.5)
REPLICA_DEPTH_SCALE = 6553.5


def is_replica(root: Path) -> bool:
    root = Path(root)
    return (root / "results").is_dir() and (root / "traj.txt").is_file()


def _cam_params(root: Path) -> dict | None:
    for p in (root / "cam_params.json", root.parent / "cam_params.json"):
        if p.is_file():
            data = json.loads(p.read_text())
            return data.get("camera", data)
    return None


class ReplicaDataset(SequenceDataset):
    """Frames of a NICE-SLAM Replica scene (e.g. ``Replica/room0``).

    Args:
        root: the scene folder holding ``results/`` and ``traj.txt``.
        intrinsics: overrides ``cam_params.json`` / the NICE-SLAM defaults.
        depth_scale: raw depth units per metre; default from ``cam_params.json`` ("scale") or 6553.5.
        step, max_frames: subsampling as in :class:`ScanNetDataset`.
        fps: for timestamps (``index / fps``).
    """

    def __init__(
        self, root: str | os.PathLike, intrinsics: Intrinsics | None = None, depth_scale: float | None = None,
        step: int = 1, max_frames: int | None = None, fps: float = 30.0,
    ):
        self.root = require_dir(Path(root), "Replica scene")
        if not is_replica(self.root):
            raise FrameError("dataset", f"{self.root} lacks results/ or traj.txt (NICE-SLAM Replica layout)")
        if not (isinstance(step, int) and step >= 1):
            raise FrameError("step", f"got {step!r}, expected an integer >= 1")
        rgb = {}
        for p in (self.root / "results").iterdir():
            m = _RGB_RE.match(p.name)
            if m:
                rgb[int(m.group(1))] = p
        if not rgb:
            raise FrameError("dataset", f"no frameNNNNNN.jpg images in {self.root / 'results'}")
        traj = np.loadtxt(self.root / "traj.txt", dtype=np.float64, ndmin=2)
        if traj.shape[1] != 16:
            raise FrameError("traj.txt", f"got {traj.shape[1]} numbers per line, expected 16 (a 4x4 pose)")
        self._poses = traj.reshape(-1, 4, 4)
        cam = _cam_params(self.root) or {}
        if intrinsics is None:
            if {"fx", "fy", "cx", "cy"} <= cam.keys():
                intrinsics = Intrinsics(float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]))
            else:
                intrinsics = REPLICA_INTRINSICS
        self.intrinsics = intrinsics
        self.depth_scale = float(depth_scale if depth_scale is not None else cam.get("scale", REPLICA_DEPTH_SCALE))
        self._rgb = rgb
        self.fps = fps
        self.frame_ids: list[int] = []
        self.skipped_poses: list[int] = []
        for n in sorted(rgb)[::step]:
            if n >= len(self._poses) or not (self.root / "results" / f"depth{n:06d}.png").exists():
                continue
            if not pose_is_valid(self._poses[n]):
                self.skipped_poses.append(n)
                continue
            self.frame_ids.append(n)
            if max_frames is not None and len(self.frame_ids) >= max_frames:
                break
        if not self.frame_ids:
            raise FrameError("dataset", f"no frame of {self.root} has colour, depth and a pose in traj.txt")

    def __len__(self) -> int:
        return len(self.frame_ids)

    def _load(self, i: int) -> Frame:
        n = self.frame_ids[i]
        raw = load_uint16(self.root / "results" / f"depth{n:06d}.png")
        rgb = load_rgb(self._rgb[n], (raw.shape[1], raw.shape[0]))
        return Frame.from_uint16_depth(
            rgb, raw, self.intrinsics, self._poses[n], scale=self.depth_scale, timestamp=n / self.fps
        )
