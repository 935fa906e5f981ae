"""Labelled ground truth of a scene: a PLY point cloud with an integer ``label`` per vertex and a class list.

The PLY follows ScanNet's ``*_vh_clean_2.labels.ply``: vertex properties ``x y z`` (float), optional
``red green blue`` (uint8) and an integer ``label`` (NYU40 id for ScanNet; 0 = unlabelled). Faces, if
present, are ignored. The class list has one ``id<TAB>name`` per line (``#`` starts a comment).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FrameError


@dataclass(frozen=True)
class LabelledPointCloud:
    """Ground-truth points of a scene.

    Attributes:
        points: [N, 3] float32 world coordinates (metres).
        labels: [N] int64 class ids (0 or any id missing from the class list = unlabelled).
        colors: optional [N, 3] uint8 RGB.
    """

    points: np.ndarray
    labels: np.ndarray
    colors: np.ndarray | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise FrameError("points", f"got shape {pts.shape}, expected (N, 3)")
        lab = np.asarray(self.labels)
        if lab.shape != (pts.shape[0],):
            raise FrameError("labels", f"got shape {lab.shape}, expected ({pts.shape[0]},)")
        if lab.dtype.kind not in "ui":
            raise FrameError("labels", f"got dtype {lab.dtype}, expected integer class ids")
        if not np.isfinite(pts).all():
            raise FrameError("points", "contains NaN or inf")
        object.__setattr__(self, "points", pts.astype(np.float32, copy=False))
        object.__setattr__(self, "labels", lab.astype(np.int64, copy=False))
        if self.colors is not None:
            col = np.asarray(self.colors)
            if col.shape != pts.shape:
                raise FrameError("colors", f"got shape {col.shape}, expected {pts.shape}")
            object.__setattr__(self, "colors", col.astype(np.uint8, copy=False))

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _plyfile():
    try:
        import plyfile
    except ImportError as exc:  # pragma: no cover - plyfile is in the `data` extra
        raise ImportError("reading PLY files needs plyfile: pip install 'embodiedsplat[data]'") from exc
    return plyfile


def read_labelled_ply(path: str | os.PathLike, label_property: str = "label") -> LabelledPointCloud:
    """Read a labelled point cloud (ScanNet ``*.labels.ply`` style, ascii or binary)."""
    path = Path(path)
    if not path.is_file():
        raise FrameError("gt", f"{path} is not a file")
    ply = _plyfile().PlyData.read(str(path))
    if "vertex" not in ply:
        raise FrameError("gt", f"{path} has no vertex element")
    v = ply["vertex"].data
    names = v.dtype.names
    for need in ("x", "y", "z", label_property):
        if need not in names:
            raise FrameError("gt", f"{path}: vertex has properties {names}, expected {need!r}")
    points = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    colors = None
    if all(c in names for c in ("red", "green", "blue")):
        colors = np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.uint8)
    return LabelledPointCloud(points, np.asarray(v[label_property]).astype(np.int64), colors)


def write_labelled_ply(path: str | os.PathLike, cloud: LabelledPointCloud, binary: bool = True) -> None:
    """Write ``cloud`` as a PLY with ``x y z [red green blue] label`` (label as ushort, like ScanNet)."""
    n = len(cloud)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if cloud.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    fields.append(("label", "u2"))
    if cloud.labels.size and (cloud.labels.min() < 0 or cloud.labels.max() > 65535):
        raise FrameError("labels", "expected ids in [0, 65535] to store them as ushort")
    arr = np.empty(n, dtype=fields)
    arr["x"], arr["y"], arr["z"] = cloud.points.T
    if cloud.colors is not None:
        arr["red"], arr["green"], arr["blue"] = cloud.colors.T
    arr["label"] = cloud.labels
    plyfile = _plyfile()
    el = plyfile.PlyElement.describe(arr, "vertex")
    plyfile.PlyData([el], text=not binary).write(str(path))


def read_class_list(path: str | os.PathLike) -> dict[int, str]:
    """Read ``id<TAB>name`` lines (whitespace also accepted) into ``{id: name}``; names may contain spaces."""
    path = Path(path)
    if not path.is_file():
        raise FrameError("classes", f"{path} is not a file")
    classes: dict[int, str] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split("\t", 1) if "\t" in line else line.split(None, 1)
        if len(parts) != 2 or not parts[0].strip().lstrip("-").isdigit() or not parts[1].strip():
            raise FrameError("classes", f"{path}:{lineno}: got {line!r}, expected 'id<TAB>name'")
        cid = int(parts[0])
        if cid in classes:
            raise FrameError("classes", f"{path}:{lineno}: id {cid} is listed twice")
        classes[cid] = parts[1].strip()
    if not classes:
        raise FrameError("classes", f"{path} lists no classes")
    return classes


def write_class_list(path: str | os.PathLike, classes: dict[int, str]) -> None:
    """Write ``{id: name}`` as ``id<TAB>name`` lines, sorted by id."""
    Path(path).write_text("".join(f"{cid}\t{name}\n" for cid, name in sorted(classes.items())))
