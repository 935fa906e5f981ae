"""Dataset folders read as encoded frames (images are sent as stored, without decoding).

Layouts:
- 7-Scenes: ``frame-%06d.color.{jpg,png}``, ``frame-%06d.depth.png`` (uint16 mm), ``frame-%06d.pose.txt``
  (4x4 camera-to-world), optional ``camera-intrinsics.txt`` (3x3 K, default fx = fy = 585, cx = 320, cy = 240).
- ScanNet export (``SensReader``): ``color/N.jpg``, ``depth/N.png`` (uint16 mm), ``pose/N.txt``,
  ``intrinsic/intrinsic_depth.txt`` (4x4). Colour is resized to the depth size when they differ;
  frames whose pose holds inf / NaN (lost tracking) are skipped.
"""

from __future__ import annotations

import io
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from embodiedsplat_proto import ingest_pb2 as pb

from .wire import encode_frame

_SEVEN = re.compile(r"frame-(\d+)\.color\.(jpg|png)$")


def open_dataset(root: str | Path, limit: int | None = None, start: int = 0) -> list[pb.Frame]:
    """All frames of a dataset folder (7-Scenes or ScanNet export) as messages, seq = frame index."""
    return list(iter_dataset(root, limit=limit, start=start))


def iter_dataset(root: str | Path, limit: int | None = None, start: int = 0) -> Iterator[pb.Frame]:
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset folder {root} does not exist")
    if (root / "color").is_dir() and (root / "pose").is_dir():
        items = _scannet(root)
    else:
        items = _seven_scenes(root)
    count = 0
    for i, frame in enumerate(items):
        if i < start:
            continue
        if limit is not None and count >= limit:
            return
        count += 1
        yield frame


def dataset_length(root: str | Path) -> int:
    root = Path(root)
    if (root / "color").is_dir():
        return len(list((root / "color").glob("*.jpg")))
    return sum(1 for p in root.iterdir() if _SEVEN.match(p.name))


def _seven_scenes(root: Path) -> Iterator[pb.Frame]:
    names = sorted((int(m.group(1)), m.group(2)) for p in root.iterdir() if (m := _SEVEN.match(p.name)))
    if not names:
        raise FileNotFoundError(f"no frame-NNNNNN.color.jpg files (7-Scenes) or color/ (ScanNet) in {root}")
    k_path = root / "camera-intrinsics.txt"
    K = np.loadtxt(k_path) if k_path.exists() else np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]])
    for idx, ext in names:
        stem = root / f"frame-{idx:06d}"
        yield encode_frame(
            seq=idx, timestamp=idx / 30.0, intrinsics=K, pose=np.loadtxt(f"{stem}.pose.txt"),
            color=Path(f"{stem}.color.{ext}").read_bytes(), depth=Path(f"{stem}.depth.png").read_bytes(),
            depth_scale=1000.0,
        )


def _scannet(root: Path) -> Iterator[pb.Frame]:
    from PIL import Image

    ids = sorted(int(p.stem) for p in (root / "color").glob("*.jpg"))
    K = np.loadtxt(root / "intrinsic" / "intrinsic_depth.txt")
    for idx in ids:
        pose = np.loadtxt(root / "pose" / f"{idx}.txt")
        if not np.isfinite(pose).all():
            continue
        depth = (root / "depth" / f"{idx}.png").read_bytes()
        color = (root / "color" / f"{idx}.jpg").read_bytes()
        dsize = Image.open(io.BytesIO(depth)).size
        img = Image.open(io.BytesIO(color))
        if img.size != dsize:
            buf = io.BytesIO()
            img.convert("RGB").resize(dsize, Image.BILINEAR).save(buf, format="JPEG", quality=92)
            color = buf.getvalue()
        yield encode_frame(
            seq=idx, timestamp=idx / 30.0, intrinsics=K, pose=pose, color=color, depth=depth, depth_scale=1000.0
        )
