"""Shared pieces of the sequence readers: indexing, image loading, pose checks."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
from PIL import Image

from ..errors import FrameError
from ..frame import Frame


def load_rgb(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """[H, W, 3] uint8 colour, resized (bilinear) to ``size = (W, H)`` when given and different."""
    img = Image.open(path).convert("RGB")
    if size is not None and img.size != tuple(size):
        img = img.resize(tuple(size), Image.BILINEAR)
    return np.asarray(img)


def load_uint16(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """[H, W] raw integer image (depth or labels), resized nearest-neighbour to ``size = (W, H)``."""
    img = Image.open(path)
    if size is not None and img.size != tuple(size):
        img = img.resize(tuple(size), Image.NEAREST)
    arr = np.asarray(img)
    if arr.ndim != 2 or arr.dtype.kind not in "ui":
        raise FrameError("depth", f"{path}: got a {arr.dtype} image of shape {arr.shape}, expected 2D uint16")
    return arr


def pose_is_valid(pose: np.ndarray) -> bool:
    """True for a finite 4x4 matrix (ScanNet marks lost tracking with inf / NaN poses)."""
    return pose.shape == (4, 4) and bool(np.isfinite(pose).all())


def require_dir(root: Path, what: str) -> Path:
    root = Path(root)
    if not root.is_dir():
        raise FrameError("dataset", f"{root} is not a directory (expected a {what} folder)")
    return root


class SequenceDataset:
    """Base of the readers: ``len``, integer indexing (negative allowed) and iteration over frames.

    Subclasses implement ``_load(i) -> Frame`` for ``0 <= i < len(self)``.
    """

    def __len__(self) -> int:
        raise NotImplementedError

    def _load(self, i: int) -> Frame:
        raise NotImplementedError

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame index {i} out of range for {n} frames")
        return self._load(i % n)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self._load(i)
