"""Numba CPU kernels for the per-frame hot path (z-buffer pairing and pair fusion).

They compute exactly what the torch code in ``fusion.py`` / ``mapper.py`` computes (the torch code
is the reference and the CUDA path); the mapper uses them for CPU maps when
``MapConfig.cpu_kernels`` is on. Arrays are zero-copy numpy views of the map's CPU tensors.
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
        if z < zmin[c] or (z == zmin[c] and g > owner[c]):
            zmin[c] = z
            owner[c] = g


def nearest_per_cell_cpu(means: torch.Tensor, cam_to_world: torch.Tensor, intrinsics, grid, stride: int):
    """Same result as ``fusion.project_to_grid`` + ``fusion.nearest_per_cell`` for CPU float32 means."""
    h, w = grid
    zmin = np.full(h * w, np.inf, dtype=np.float32)
    owner = np.full(h * w, -1, dtype=np.int64)
    T = cam_to_world.to(torch.float32).numpy()
    _zbuffer(
        means.numpy(), np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]),
        np.float32(intrinsics.fx), np.float32(intrinsics.fy), np.float32(intrinsics.cx), np.float32(intrinsics.cy),
        stride, h, w, zmin, owner,
    )
    return torch.from_numpy(zmin), torch.from_numpy(owner)


@numba.njit(cache=True, nogil=True)  # serial: ~1 ms for 60K pairs; avoids a second spinning thread pool
def _fuse_pairs(li, gi, l_means, l_colors, l_scales, l_opac, l_quats, l_conf, l_idx,
                g_means, g_colors, g_scales, g_opac, g_quats, g_conf, g_sidx, g_sw):  # pragma: no cover
    S = g_sidx.shape[1]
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
        nrm = 0.0
        q = np.empty(4, dtype=np.float32)
        for k in range(4):
            q[k] = (wl * sign * l_quats[i, k] + wg * g_quats[g, k]) / den
            nrm += q[k] * q[k]
        nrm = max(math.sqrt(nrm), 1e-12)
        for k in range(4):
            g_quats[g, k] = q[k] / nrm
        if l_idx[i] >= 0:  # Algorithm 1 on a sorted cache: scale, insert, drop the tail
            keep = wg / den
            new_w = (wl / den) * wl
            pos = 0
            for j in range(S):
                g_sw[g, j] = g_sw[g, j] * keep
                if g_sw[g, j] >= new_w:
                    pos += 1
            if pos < S:
                for j in range(S - 1, pos, -1):
                    g_sw[g, j] = g_sw[g, j - 1]
                    g_sidx[g, j] = g_sidx[g, j - 1]
                g_sw[g, pos] = new_w
                g_sidx[g, pos] = l_idx[i]
        g_conf[g] = den  # eq. 2b


def fuse_pairs_cpu(store, local, li: torch.Tensor, gi: torch.Tensor, l_idx: torch.Tensor) -> None:
    """In-place fusion of pairs (li, gi) into a CPU float32 store (see ``OnlineMapper._fuse``)."""
    d = store.data
    _fuse_pairs(
        li.numpy(), gi.numpy(), local.means.numpy(), local.colors.numpy(), local.scales.numpy(),
        local.opacities.numpy(), local.quats.numpy(), local.confidence.numpy(), l_idx.numpy(),
        d["means"].numpy(), d["colors"].numpy(), d["scales"].numpy(), d["opacities"].numpy(),
        d["quats"].numpy(), d["confidence"].numpy(), d["sem_idx"].numpy(), d["sem_w"].numpy(),
    )
