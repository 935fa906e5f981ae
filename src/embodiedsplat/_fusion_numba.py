"""numba kernels of ``fusion`` (the torch code there is the reference and the CUDA path).

* :func:`zbuffer_numba`: ``fusion.project_to_grid`` + ``fusion.nearest_per_cell`` in one pass.
  Tie rule, as in the reference: among Gaussians at the same minimum depth of a cell the largest
  id owns it.
* :func:`fuse_pairs_numba`: eq. 2a / 2b for the geometry of the pairs, in place.

Serial on purpose: ~1 ms for 60K pairs; a second spinning thread pool next to torch's costs more
than it gains on a loaded machine. Arrays are zero-copy numpy views of CPU float32 tensors.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch


@numba.njit(cache=True, nogil=True)
def _zbuffer(means, R, t, fx, fy, cx, cy, stride, h, w, zmin, owner):  # pragma: no cover - jitted
    off = stride // 2
    for g in range(means.shape[0]):
        dx = means[g, 0] - t[0]
        dy = means[g, 1] - t[1]
        dz = means[g, 2] - t[2]
        # camera = R^T (x - t)
        x = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
        y = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
        z = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
        if z <= 1e-6:
            continue
        u = fx * x / z + cx
        v = fy * y / z + cy
        col = np.float32(np.round(np.float32((u - off) / stride)))
        row = np.float32(np.round(np.float32((v - off) / stride)))
        if col < 0 or col >= w or row < 0 or row >= h:
            continue
        c = int(row) * w + int(col)
        # the tie rule of fusion.nearest_per_cell: equal depth -> the largest id
        if z < zmin[c] or (z == zmin[c] and g > owner[c]):
            zmin[c] = z
            owner[c] = g


def zbuffer_numba(means: torch.Tensor, cam_to_world: torch.Tensor, intrinsics, grid, stride: int):
    """(zmin [h*w] float32, owner [h*w] int64) of CPU float32 ``means`` [M, 3]; see ``fusion.zbuffer``."""
    h, w = grid
    zmin = np.full(h * w, np.inf, dtype=np.float32)
    owner = np.full(h * w, -1, dtype=np.int64)
    T = cam_to_world.to(torch.float32).numpy()
    _zbuffer(
        means.contiguous().numpy(), np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]),
        np.float32(intrinsics.fx), np.float32(intrinsics.fy), np.float32(intrinsics.cx), np.float32(intrinsics.cy),
        stride, h, w, zmin, owner,
    )
    return torch.from_numpy(zmin), torch.from_numpy(owner)


@numba.njit(cache=True, nogil=True)
def _fuse_pairs(li, gi, l_means, l_colors, l_scales, l_opac, l_quats, l_conf,
                g_means, g_colors, g_scales, g_opac, g_quats, g_conf):  # pragma: no cover - jitted
    for p in range(li.shape[0]):
        i = li[p]
        g = gi[p]
        wl = l_conf[i]
        wg = g_conf[g]
        den = wl + wg
        for k in range(3):  # eq. 2a
            g_means[g, k] = (wl * l_means[i, k] + wg * g_means[g, k]) / den
            g_colors[g, k] = (wl * l_colors[i, k] + wg * g_colors[g, k]) / den
            g_scales[g, k] = (wl * l_scales[i, k] + wg * g_scales[g, k]) / den
        g_opac[g] = (wl * l_opac[i] + wg * g_opac[g]) / den
        dot = 0.0
        for k in range(4):
            dot += l_quats[i, k] * g_quats[g, k]
        sign = -1.0 if dot < 0 else 1.0
        q0 = (wl * sign * l_quats[i, 0] + wg * g_quats[g, 0]) / den
        q1 = (wl * sign * l_quats[i, 1] + wg * g_quats[g, 1]) / den
        q2 = (wl * sign * l_quats[i, 2] + wg * g_quats[g, 2]) / den
        q3 = (wl * sign * l_quats[i, 3] + wg * g_quats[g, 3]) / den
        nrm = max(math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3), 1e-12)
        g_quats[g, 0] = q0 / nrm
        g_quats[g, 1] = q1 / nrm
        g_quats[g, 2] = q2 / nrm
        g_quats[g, 3] = q3 / nrm
        g_conf[g] = den  # eq. 2b


def fuse_pairs_numba(glob: dict, local, li: torch.Tensor, gi: torch.Tensor) -> None:
    """In-place ``fusion.fuse_pairs`` on contiguous CPU float32 tensors (``glob``: live-row views)."""
    _fuse_pairs(
        li.numpy(), gi.numpy(), local.means.numpy(), local.colors.numpy(), local.scales.numpy(),
        local.opacities.numpy(), local.quats.numpy(), local.confidence.numpy(),
        glob["means"].numpy(), glob["colors"].numpy(), glob["scales"].numpy(), glob["opacities"].numpy(),
        glob["quats"].numpy(), glob["confidence"].numpy(),
    )
