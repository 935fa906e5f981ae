"""Write a synthetic scene in the ScanNet export layout (plus labels), deterministically from a seed.

```
out/color/N.jpg  depth/N.png (uint16 mm)  pose/N.txt  intrinsic/intrinsic_{color,depth}.txt
out/label-filt/N.png (uint16 NYU40 id, 0 = none)  instance-filt/N.png (uint16, 0 = none)
out/part-filt/N.png (uint16 part id, 0 = none; synthetic extra used by the simulated perception)
out/classes.txt  out/<name>_vh_clean_2.labels.ply  out/scene.json
```
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ..datasets.labels import LabelledPointCloud, write_class_list, write_labelled_ply
from ..frame import Intrinsics
from .render import render_view
from .scene import CLASSES, Scene, make_scene
from .sensor import SensorNoise, corrupt_depth, corrupt_rgb
from .trajectory import exploration_trajectory


@dataclass(frozen=True)
class SceneSpec:
    """What to generate. Defaults: 320x240, 100 frames, ScanNet-like depth camera scaled to 320 px."""

    seed: int = 0
    room_type: str | None = None
    n_frames: int = 100
    width: int = 320
    height: int = 240
    fx: float = 288.0
    fy: float = 288.0
    gt_voxel: float = 0.02
    """Voxel size (m) of the GT point cloud (union of the noise-free views, one point per voxel)."""
    gt_pixel_stride: int = 2
    noise: SensorNoise = field(default_factory=SensorNoise)

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fy, (self.width - 1) / 2, (self.height - 1) / 2)


@dataclass
class GeneratedScene:
    root: Path
    scene: Scene
    gt_path: Path
    classes_path: Path
    num_points: int
    poses: np.ndarray = field(repr=False)


def _voxel_unique(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the first one)."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(0)
    dims = keys.max(0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, first = np.unique(flat, return_index=True)
    return np.sort(first)


def generate_scene(out_dir: str | os.PathLike, spec: SceneSpec | None = None, name: str | None = None) -> GeneratedScene:
    """Render ``spec`` into ``out_dir`` (created); returns paths and the scene description."""
    spec = spec or SceneSpec()
    root = Path(out_dir)
    name = name or f"synth{spec.seed:04d}"
    for d in ("color", "depth", "pose", "intrinsic", "label-filt", "instance-filt", "part-filt"):
        (root / d).mkdir(parents=True, exist_ok=True)
    scene = make_scene(spec.seed, spec.room_type)
    poses = exploration_trajectory(scene.size, spec.n_frames, spec.seed, radius=0.55 * scene.free_radius / 0.95)
    K = spec.intrinsics
    Kmat = np.eye(4)
    Kmat[0, 0], Kmat[1, 1], Kmat[0, 2], Kmat[1, 2] = K.fx, K.fy, K.cx, K.cy
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", Kmat, fmt="%.6f")
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", Kmat, fmt="%.6f")
    rng = np.random.default_rng(spec.seed + 104729)
    cls_of_box = torch.as_tensor(scene.classes)
    inst_of_box = torch.as_tensor(scene.instances)
    part_of_box = torch.as_tensor(scene.parts)
    gt_pts, gt_lab, gt_col = [], [], []
    s = spec.gt_pixel_stride
    for i, pose in enumerate(poses):
        r = render_view(scene, pose, K, spec.width, spec.height)
        hit = r.box >= 0
        b = r.box.clamp(min=0)
        sem = torch.where(hit, cls_of_box[b], 0).numpy().astype(np.uint16)
        ins = torch.where(hit, inst_of_box[b], 0).numpy().astype(np.uint16)
        prt = torch.where(hit, part_of_box[b], 0).numpy().astype(np.uint16)
        ray = torch.as_tensor(pose[:3, 3], dtype=torch.float32) - r.points
        ray_cos = (r.normal * ray).sum(-1).abs() / ray.norm(dim=-1).clamp(min=1e-6)
        depth_mm = corrupt_depth(r.depth, r.normal, ray_cos, spec.noise, rng)
        rgb = corrupt_rgb(r.rgb, spec.noise, rng)
        Image.fromarray(rgb).save(root / "color" / f"{i}.jpg", quality=92)
        Image.fromarray(depth_mm).save(root / "depth" / f"{i}.png")
        Image.fromarray(sem).save(root / "label-filt" / f"{i}.png")
        Image.fromarray(ins).save(root / "instance-filt" / f"{i}.png")
        Image.fromarray(prt).save(root / "part-filt" / f"{i}.png")
        np.savetxt(root / "pose" / f"{i}.txt", pose, fmt="%.9f")
        m = hit[::s, ::s] & (r.depth[::s, ::s] < spec.noise.max_range)
        gt_pts.append(r.points[::s, ::s][m].numpy())
        gt_lab.append(sem[::s, ::s][m.numpy()])
        gt_col.append((r.rgb[::s, ::s][m].numpy() * 255).astype(np.uint8))
    pts = np.concatenate(gt_pts)
    keep = _voxel_unique(pts, spec.gt_voxel)
    cloud = LabelledPointCloud(pts[keep], np.concatenate(gt_lab)[keep].astype(np.int64), np.concatenate(gt_col)[keep])
    gt_path = root / f"{name}_vh_clean_2.labels.ply"
    write_labelled_ply(gt_path, cloud)
    classes_path = root / "classes.txt"
    write_class_list(classes_path, CLASSES)
    meta = scene.to_json()
    meta["spec"] = {k: v for k, v in asdict(spec).items() if k != "noise"}
    meta["spec"]["noise"] = asdict(spec.noise)
    meta["name"] = name
    (root / "scene.json").write_text(json.dumps(meta, indent=1))
    return GeneratedScene(root, scene, gt_path, classes_path, len(cloud), poses)
