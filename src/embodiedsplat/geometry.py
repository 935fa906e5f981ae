"""Small vectorised geometry helpers (rotations, quaternions, projection)."""

from __future__ import annotations

import torch


def quaternion_from_matrix(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [N, 3, 3] -> unit quaternions [N, 4] (w, x, y, z), w >= 0.

    Branch-free form (Shepperd): pick, per matrix, the best-conditioned of the four candidates.
    """
    m = R.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    cand = torch.stack(
        [
            torch.stack([1 + m00 + m11 + m22, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
            torch.stack([m[:, 2, 1] - m[:, 1, 2], 1 + m00 - m11 - m22, m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0]], -1),
            torch.stack([m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0], 1 - m00 + m11 - m22, m[:, 1, 2] + m[:, 2, 1]], -1),
            torch.stack([m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        1,
    )  # [N, 4 candidates, 4]
    diag = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = diag.argmax(-1)
    q = cand[torch.arange(m.shape[0], device=m.device), best]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(q[:, :1] < 0, -q, q)


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of wxyz quaternions [..., 4] (broadcasting)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def quaternion_z_to(axis: torch.Tensor) -> torch.Tensor:
    """Unit quaternions [N, 4] (wxyz) of the shortest rotation taking +z onto unit vectors ``axis`` [N, 3].

    q = normalise(1 + z.a, z x a) = normalise(1 + a_z, -a_y, a_x, 0); the antipodal case a = -z
    (undefined axis) uses a half turn about x.
    """
    w = 1.0 + axis[:, 2]
    q = torch.stack([w, -axis[:, 1], axis[:, 0], torch.zeros_like(w)], -1)
    n = q.norm(dim=-1, keepdim=True)
    flip = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=q.dtype, device=q.device)
    return torch.where(n > 1e-6, q / n.clamp_min(1e-12), flip)


def matrix_from_quaternion(q: torch.Tensor) -> torch.Tensor:
    """Quaternions [..., 4] (w, x, y, z; normalised here) -> rotation matrices [..., 3, 3]."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(q.shape[:-1] + (3, 3))


def covariances(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """Sigma = R S S^T R^T: quats [N, 4] wxyz, scales [N, 3] std-devs -> [N, 3, 3]."""
    RS = matrix_from_quaternion(quats) * scales[:, None, :]
    return RS @ RS.transpose(1, 2)


def world_to_camera(points: torch.Tensor, cam_to_world: torch.Tensor) -> torch.Tensor:
    """points [N, 3] world -> [N, 3] camera coordinates for a [4, 4] camera-to-world pose."""
    T = cam_to_world.to(points.device, points.dtype)
    R, t = T[:3, :3], T[:3, 3]
    return (points - t) @ R
