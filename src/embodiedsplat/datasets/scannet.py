"""ScanNet export layout (``reader.py`` of the ScanNet toolkit), also written by the synthetic benchmark.

```
scene/color/N.jpg          colour (any resolution; resized to the depth resolution)
scene/depth/N.png          uint16 millimetres, 0 = no depth
scene/pose/N.txt           4x4 camera-to-world (inf / NaN when tracking was lost: skipped, counted)
scene/intrinsic/intrinsic_depth.txt, intrinsic_color.txt   4x4 camera matrices
scene/label-filt/N.png     optional uint16 class ids, 0 = unlabelled
scene/instance-filt/N.png  optional uint16 instance ids, 0 = none
```
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from PIL import Image

from ..errors import FrameError
from ..frame import Frame, Intrinsics
from .base import SequenceDataset, load_rgb, load_uint16, pose_is_valid, require_dir

_ID_RE = re.compile(r"^(\d+)\.(jpg|jpeg|png)$")


def is_scannet(root: Path) -> bool:
    return all((Path(root) / d).is_dir() for d in ("color", "depth", "pose"))


class ScanNetDataset(SequenceDataset):
    """Frames of a ScanNet-export scene folder in frame-id order, at the depth resolution.

    Args:
        root: the scene folder.
        step: keep every ``step``-th frame id (ScanNet evaluations often use 10 or 20).
        max_frames: stop after this many frames (after ``step``).
        depth_scale: raw depth units per metre (ScanNet: 1000).
        fps: frame rate used for timestamps (``timestamp = frame_id / fps``).

    Attributes:
        frame_ids: ids of the frames served, in order.
        skipped_poses: frame ids dropped because their pose was not finite.
        intrinsics: depth-camera intrinsics (the colour image is resized to the depth resolution).
    """

    def __init__(
        self, root: str | os.PathLike, step: int = 1, max_frames: int | None = None,
        depth_scale: float = 1000.0, fps: float = 30.0,
    ):
        self.root = require_dir(Path(root), "ScanNet scene")
        if not is_scannet(self.root):
            raise FrameError("dataset", f"{self.root} lacks color/, depth/ or pose/ (ScanNet export layout)")
        if not (isinstance(step, int) and step >= 1):
            raise FrameError("step", f"got {step!r}, expected an integer >= 1")
        colors = {}
        for p in (self.root / "color").iterdir():
            m = _ID_RE.match(p.name)
            if m:
                colors[int(m.group(1))] = p
        if not colors:
            raise FrameError("dataset", f"no N.jpg colour images in {self.root / 'color'}")
        self._color = colors
        ids = sorted(colors)[::step]
        self.frame_ids: list[int] = []
        self.skipped_poses: list[int] = []
        self._poses: dict[int, np.ndarray] = {}
        for n in ids:
            pose_path = self.root / "pose" / f"{n}.txt"
            if not pose_path.exists() or not (self.root / "depth" / f"{n}.png").exists():
                continue
            with np.errstate(all="ignore"):
                pose = np.loadtxt(pose_path, dtype=np.float64).reshape(-1)
            if pose.size != 16 or not pose_is_valid(pose.reshape(4, 4)):
                self.skipped_poses.append(n)
                continue
            self._poses[n] = pose.reshape(4, 4)
            self.frame_ids.append(n)
            if max_frames is not None and len(self.frame_ids) >= max_frames:
                break
        if not self.frame_ids:
            raise FrameError("dataset", f"no frame of {self.root} has colour, depth and a finite pose")
        first_depth = Image.open(self.root / "depth" / f"{self.frame_ids[0]}.png")
        self.size = first_depth.size  # (W, H)
        k_depth = self.root / "intrinsic" / "intrinsic_depth.txt"
        k_color = self.root / "intrinsic" / "intrinsic_color.txt"
        if k_depth.exists():
            self.intrinsics = Intrinsics.from_matrix(np.loadtxt(k_depth))
        elif k_color.exists():  # scale the colour intrinsics to the depth resolution
            cw, ch = Image.open(colors[self.frame_ids[0]]).size
            kc = Intrinsics.from_matrix(np.loadtxt(k_color))
            self.intrinsics = kc.scaled(self.size[0] / cw, self.size[1] / ch)
        else:
            raise FrameError("intrinsics", f"{self.root / 'intrinsic'} has neither intrinsic_depth.txt "
                             "nor intrinsic_color.txt")
        self.depth_scale = depth_scale
        self.fps = fps

    @property
    def has_labels(self) -> bool:
        return (self.root / "label-filt").is_dir() and (self.root / "instance-filt").is_dir()

    def __len__(self) -> int:
        return len(self.frame_ids)

    def timestamp(self, i: int) -> float:
        return self.frame_ids[i] / self.fps

    def index_of_timestamp(self, timestamp: float) -> int | None:
        """Index of the frame with this timestamp (as produced by this reader), or None."""
        n = int(round(timestamp * self.fps))
        try:
            return self.frame_ids.index(n)
        except ValueError:
            return None

    def pose(self, i: int) -> np.ndarray:
        return self._poses[self.frame_ids[i]].copy()

    def _load(self, i: int) -> Frame:
        n = self.frame_ids[i]
        rgb = load_rgb(self._color[n], self.size)
        raw = load_uint16(self.root / "depth" / f"{n}.png", self.size)
        return Frame.from_uint16_depth(
            rgb, raw, self.intrinsics, self._poses[n], scale=self.depth_scale, timestamp=self.timestamp(i)
        )

    def labels(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(semantic, instance) label images of frame ``i`` at the depth resolution.

        Returns:
            semantic: [H, W] int64 class ids, 0 = unlabelled.
            instance: [H, W] int64 instance ids, 0 = none.
        """
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame index {i} out of range for {len(self)} frames")
        n = self.frame_ids[i % len(self)]
        sem_path = self.root / "label-filt" / f"{n}.png"
        ins_path = self.root / "instance-filt" / f"{n}.png"
        if not sem_path.exists() or not ins_path.exists():
            raise FrameError("labels", f"frame {n} of {self.root} has no label-filt/instance-filt image")
        sem = load_uint16(sem_path, self.size).astype(np.int64)
        ins = load_uint16(ins_path, self.size).astype(np.int64)
        return sem, ins
