"""Keyframe selection by pose distance (supp. A.1 "Keyframe Selection", eq. 9)."""

from __future__ import annotations

import numpy as np
import torch


def _f64(pose) -> np.ndarray:
    if isinstance(pose, torch.Tensor):
        if pose.dtype == torch.float64 and pose.device.type == "cpu" and not pose.requires_grad:
            return pose.numpy()   # a validated pose (check_pose): a view, no conversion
        return pose.detach().cpu().double().numpy()
    return np.asarray(pose, dtype=np.float64)


def pose_distance(pose_a: torch.Tensor, pose_b: torch.Tensor) -> float:
    """dist(T_rel) = sqrt(|t_rel|^2 + 2/3 tr(I - R_rel)) between two [4, 4] camera-to-world poses.

    In float64 numpy: it runs for every frame, on a service's event loop and its workers, where each
    tiny torch op may wait a GIL switch interval (torch took 8x longer here on a busy machine)."""
    rel = np.linalg.inv(_f64(pose_a)) @ _f64(pose_b)
    t = rel[:3, 3]
    trace_term = max(3.0 - float(np.trace(rel[:3, :3])), 0.0)
    return float(np.sqrt(float(t @ t) + 2.0 / 3.0 * trace_term))


class KeyframeSelector:
    """Accepts a frame when its pose distance to the last keyframe exceeds ``threshold``.

    The first frame is always a keyframe; the first ``warmup`` frames are all accepted.
    """

    def __init__(self, threshold: float = 0.1, warmup: int = 0):
        self.threshold = float(threshold)
        self.warmup = int(warmup)
        self.last_pose: torch.Tensor | None = None
        self.seen = 0
        self._last_np: np.ndarray | None = None   # float64 numpy copy of last_pose, for distance()
        self._last_src: torch.Tensor | None = None
        self._memo: tuple | None = None   # (last keyframe, pose bytes, distance): the test, then the skip, of one frame

    def distance(self, pose: torch.Tensor) -> float:
        """Distance to the last keyframe (inf before the first)."""
        if self.last_pose is None:
            return float("inf")
        if self._last_np is None or self._last_src is not self.last_pose:   # last_pose may be reassigned
            self._last_np, self._last_src = _f64(self.last_pose), self.last_pose
        b = _f64(pose)
        key = b.tobytes() if b.dtype == np.float64 and b.shape == (4, 4) else None
        memo = self._memo
        if key is not None and memo is not None and memo[0] is self._last_src and memo[1] == key:
            return memo[2]   # the same pose against the same keyframe (a service's test, then its skip_frame)
        d = pose_distance(self._last_np, b)
        self._memo = (self._last_src, key, d)
        return d

    def is_keyframe(self, pose: torch.Tensor, distance: float | None = None) -> bool:
        """Decision only; call :meth:`commit` once the frame has been applied. ``distance``: this pose's
        :meth:`distance`, when the caller has it already."""
        if self.seen < self.warmup:
            return True
        return (self.distance(pose) if distance is None else distance) > self.threshold

    def commit(self, pose: torch.Tensor, keyframe: bool) -> None:
        self.seen += 1
        if keyframe:
            self.last_pose = pose.detach().to(torch.float64).cpu().clone()

    def state_dict(self) -> dict:
        return {"last_pose": None if self.last_pose is None else self.last_pose.clone(), "seen": self.seen}

    def load_state_dict(self, state: dict) -> None:
        self.last_pose = state["last_pose"]
        self.seen = int(state["seen"])
