"""A textured two-plane scene (a wall and a floor) ray-cast exactly: colour and the true depth, for the
stereo tests. Texture = bilinear value noise on a 1.5 cm grid over the world coordinates of each plane."""

from __future__ import annotations

import numpy as np
import torch

from embodiedsplat import Intrinsics

H, W = 120, 160
K = Intrinsics(130.0, 130.0, 79.5, 59.5)


class TwoPlanes:
    def __init__(self, seed: int = 0, wall_z: float = 3.0, floor_y: float = 1.0):
        rng = np.random.default_rng(seed)
        self.tex = [rng.random((400, 400)) for _ in range(2)]
        self.wall_z, self.floor_y = wall_z, floor_y

    def _sample(self, tex: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        x, y = (a / 0.015) % 399, (b / 0.015) % 399
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - x0, y - y0
        t = tex
        return ((1 - fx) * (1 - fy) * t[y0, x0] + fx * (1 - fy) * t[y0, x0 + 1]
                + (1 - fx) * fy * t[y0 + 1, x0] + fx * fy * t[y0 + 1, x0 + 1])

    def render(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rgb [H, W, 3] uint8, depth [H, W] float32 z-depth) seen from camera-to-world ``pose``."""
        v, u = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
        ray = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1) @ pose[:3, :3].T
        o = pose[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_wall = (self.wall_z - o[2]) / ray[..., 2]
            t_floor = (self.floor_y - o[1]) / ray[..., 1]
        t_wall = np.where(t_wall > 0, t_wall, np.inf)
        t_floor = np.where(t_floor > 0, t_floor, np.inf)
        floor = t_floor < t_wall
        t = np.where(floor, t_floor, t_wall)  # camera z of the ray is 1, so t is the z-depth
        p = o + ray * t[..., None]
        g = np.where(floor, self._sample(self.tex[1], p[..., 0] + 50, p[..., 2] + 50),
                     self._sample(self.tex[0], p[..., 0] + 50, p[..., 1] + 50))
        rgb = np.clip(40 + 180 * g, 0, 255).astype(np.uint8)
        return np.repeat(rgb[..., None], 3, -1), t.astype(np.float32)


def pose_at(x: float, yaw_deg: float = 0.0, y: float = 0.0) -> np.ndarray:
    a = np.deg2rad(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [x, y, 0.0]
    return T


def as_tensor_pose(T: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(T)
