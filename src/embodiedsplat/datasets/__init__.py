"""Dataset readers: each yields validated :class:`~embodiedsplat.Frame` objects.

``open_dataset(path)`` detects the layout (7-Scenes, ScanNet export, NICE-SLAM Replica, TUM RGB-D).
Ground truth for 3D semantic segmentation: :func:`read_labelled_ply` and :func:`read_class_list`.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import FrameError
from .base import SequenceDataset
from .labels import (
    LabelledPointCloud,
    read_class_list,
    read_labelled_ply,
    write_class_list,
    write_labelled_ply,
)
from .replica import ReplicaDataset, is_replica
from .scannet import ScanNetDataset, is_scannet
from .seven_scenes import _FRAME_RE, SevenScenesDataset, default_data_root
from .tum import TUMDataset, is_tum


def detect_layout(path: str | os.PathLike) -> str:
    """Name of the layout of a sequence folder: "scannet", "replica", "tum" or "7scenes"."""
    root = Path(path)
    if not root.is_dir():
        raise FrameError("dataset", f"{root} is not a directory")
    if is_scannet(root):
        return "scannet"
    if is_replica(root):
        return "replica"
    if is_tum(root):
        return "tum"
    if any(_FRAME_RE.match(p.name) for p in root.iterdir()):
        return "7scenes"
    raise FrameError(
        "dataset",
        f"{root}: unknown layout, expected ScanNet export (color/ depth/ pose/), NICE-SLAM Replica "
        "(results/ traj.txt), TUM RGB-D (rgb.txt depth.txt groundtruth.txt) or 7-Scenes (frame-N.color.jpg)",
    )


_READERS = {"scannet": ScanNetDataset, "replica": ReplicaDataset, "tum": TUMDataset, "7scenes": SevenScenesDataset}


def open_dataset(path: str | os.PathLike, layout: str | None = None, **kwargs):
    """Open a sequence folder with the reader of its (detected or given) layout; ``kwargs`` go to the reader."""
    layout = layout or detect_layout(path)
    if layout not in _READERS:
        raise FrameError("layout", f"got {layout!r}, expected one of {sorted(_READERS)}")
    return _READERS[layout](path, **kwargs)


__all__ = [
    "LabelledPointCloud", "ReplicaDataset", "ScanNetDataset", "SequenceDataset", "SevenScenesDataset",
    "TUMDataset", "default_data_root", "detect_layout", "open_dataset", "read_class_list",
    "read_labelled_ply", "write_class_list", "write_labelled_ply",
]
