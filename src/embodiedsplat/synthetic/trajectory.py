"""Smooth exploration trajectories inside a room: a wobbly loop around the free centre, looking outward."""

from __future__ import annotations

import numpy as np


def look_pose(position: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
    """Camera-to-world [4, 4] (OpenCV axes: x right, y down, z forward) looking along yaw/pitch, z up."""
    f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, f, position
    return T


def exploration_trajectory(size: tuple[float, float, float], n_frames: int, seed: int,
                           radius: float = 0.6, turns: float = 1.25) -> np.ndarray:
    """[n_frames, 4, 4] camera-to-world poses: a loop of ~``radius`` m around the room centre.

    The camera sweeps its heading ``turns`` times around (outward-looking, with a slow side-to-side
    sway), bobs in height between ~1.2 and 1.6 m and pitches down 10-35 degrees, so the walls, the
    floor and the furniture along the walls are all seen from several distances and angles.
    """
    rng = np.random.default_rng(seed + 7919)
    W, D, _ = size
    t = np.linspace(0.0, 1.0, n_frames, endpoint=False)
    ph = rng.uniform(0, 2 * np.pi, 4)
    ang = 2 * np.pi * t + ph[0]
    r = radius * (1 + 0.25 * np.sin(2 * np.pi * 3 * t + ph[1]))
    pos = np.stack([W / 2 + r * np.cos(ang), D / 2 + 0.8 * r * np.sin(ang),
                    1.4 + 0.2 * np.sin(2 * np.pi * 2 * t + ph[2])], 1)
    yaw = ph[3] + 2 * np.pi * turns * t + 0.35 * np.sin(2 * np.pi * 5 * t)
    pitch = np.deg2rad(-22 + 12 * np.sin(2 * np.pi * 3.5 * t + ph[1]))
    return np.stack([look_pose(p, y, q) for p, y, q in zip(pos, yaw, pitch, strict=True)])
