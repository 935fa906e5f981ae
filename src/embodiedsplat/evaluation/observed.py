"""Which ground-truth points some frame observes (a depth test), to score what a map could know.

A point is observed by a frame when it projects inside the image in front of the camera and the
frame's depth at that pixel agrees with the point's depth within ``max(abs_tol, rel_tol * z)``
(holes never observe). GT that no frame sees cannot be mapped; scoring it too mixes exploration
coverage into recognition, so the protocol reports both.
"""

from __future__ import annotations

import numpy as np
import torch

from ..errors import FrameError
from ..frame import Frame


class ObservedPoints:
    """Accumulates ``mask`` [N] bool over frames.

    Args:
        points: [N, 3] float world points.
        abs_tol: metres; rel_tol: fraction of the depth (sensor noise grows with depth).
    """

    def __init__(self, points: np.ndarray, abs_tol: float = 0.05, rel_tol: float = 0.03):
        pts = np.asarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise FrameError("points", f"got shape {pts.shape}, expected [N, 3]")
        if not (abs_tol > 0 and rel_tol >= 0):
            raise FrameError("abs_tol", f"got {abs_tol!r} / {rel_tol!r}, expected > 0 / >= 0")
        self.points = torch.from_numpy(pts)
        self.abs_tol, self.rel_tol = float(abs_tol), float(rel_tol)
        self.seen = torch.zeros(pts.shape[0], dtype=torch.bool)
        self.frames = 0

    def add(self, frame: Frame) -> None:
        K = frame.intrinsics
        T = frame.pose.double()
        cam = (self.points - T[:3, 3]) @ T[:3, :3]  # world -> camera: R^T (p - t)   [N, 3]
        z = cam[:, 2]
        front = z > 1e-6
        zs = torch.where(front, z, torch.ones_like(z))
        u = torch.round(K.fx * cam[:, 0] / zs + K.cx).long()
        v = torch.round(K.fy * cam[:, 1] / zs + K.cy).long()
        H, W = frame.height, frame.width
        inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        d = frame.depth.double()[v.clamp(0, H - 1), u.clamp(0, W - 1)]
        ok = inside & (d > 0) & torch.isfinite(d) & ((d - z).abs() <= torch.clamp(self.rel_tol * z, min=self.abs_tol))
        self.seen |= ok
        self.frames += 1

    @property
    def mask(self) -> np.ndarray:
        """[N] bool: observed by at least one added frame."""
        return self.seen.numpy().copy()
