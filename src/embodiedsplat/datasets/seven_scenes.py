"""Microsoft 7-Scenes layout: ``frame-%06d.{color.jpg,depth.png,pose.txt}`` + ``camera-intrinsics.txt``."""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from PIL import Image

from ..errors import FrameError
from ..frame import Frame, Intrinsics

_FRAME_RE = re.compile(r"frame-(\d+)\.color\.(jpg|png)$")


def default_data_root() -> Path:
    """The one configurable data location: ``$EMBODIEDSPLAT_DATA``, else ``<repo>/../shared/data``."""
    env = os.environ.get("EMBODIEDSPLAT_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / ".." / "shared" / "data"


class SevenScenesDataset:
    """Frames of one 7-Scenes sequence folder, in index order.

    Depth is uint16 millimetres with 0 and 65535 meaning "no depth"; colour and depth share the
    intrinsics in ``camera-intrinsics.txt`` (default fx = fy = 585, cx = 320, cy = 240).
    """

    def __init__(self, root: str | os.PathLike, depth_scale: float = 1000.0):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FrameError("dataset", f"{self.root} is not a directory")
        names = sorted(p.name for p in self.root.iterdir() if _FRAME_RE.match(p.name))
        if not names:
            raise FrameError("dataset", f"no frame-NNNNNN.color.jpg files in {self.root}")
        self.ids = [int(_FRAME_RE.match(n).group(1)) for n in names]
        self._color_ext = {int(_FRAME_RE.match(n).group(1)): _FRAME_RE.match(n).group(2) for n in names}
        k_path = self.root / "camera-intrinsics.txt"
        K = np.loadtxt(k_path) if k_path.exists() else np.array([[585, 0, 320], [0, 585, 240], [0, 0, 1.0]])
        self.intrinsics = Intrinsics.from_matrix(K)
        self.depth_scale = depth_scale

    def __len__(self) -> int:
        return len(self.ids)

    def paths(self, i: int) -> tuple[Path, Path, Path]:
        n = self.ids[i]
        stem = self.root / f"frame-{n:06d}"
        return (Path(f"{stem}.color.{self._color_ext[n]}"), Path(f"{stem}.depth.png"), Path(f"{stem}.pose.txt"))

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i %= len(self)
        color, depth, pose = self.paths(i)
        rgb = np.asarray(Image.open(color).convert("RGB"))
        raw = np.asarray(Image.open(depth))
        return Frame.from_uint16_depth(
            rgb, raw, self.intrinsics, np.loadtxt(pose), scale=self.depth_scale, timestamp=self.ids[i] / 30.0
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]
