"""Numba CPU kernels for the per-frame hot path: local Gaussians, z-buffer pairing, pair fusion.

They compute what the torch code in ``gaussians.py`` / ``fusion.py`` / ``mapper.py`` computes (the
torch code is the reference and the CUDA path; tests compare the two); the mapper uses them for
CPU maps when ``MapConfig.cpu_kernels`` is on. Arrays are zero-copy numpy views of CPU tensors.
The kernels are serial: one frame is ~100K cells, and a second spinning thread pool next to
torch's costs more than it gains on a loaded machine.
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
        q0 = (wl * sign * l_quats[i, 0] + wg * g_quats[g, 0]) / den
        q1 = (wl * sign * l_quats[i, 1] + wg * g_quats[g, 1]) / den
        q2 = (wl * sign * l_quats[i, 2] + wg * g_quats[g, 2]) / den
        q3 = (wl * sign * l_quats[i, 3] + wg * g_quats[g, 3]) / den
        nrm = max(math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3), 1e-12)
        g_quats[g, 0] = q0 / nrm
        g_quats[g, 1] = q1 / nrm
        g_quats[g, 2] = q2 / nrm
        g_quats[g, 3] = q3 / nrm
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


@numba.njit(cache=True, nogil=True)
def _local(depth, rgb, ids, has_ids, stride, fx, fy, cx, cy, R, t, qp, dmin, dmax, focal, thickness,
           noise_a, noise_b, opacity, conf_depth, min_conf, out_means, out_colors, out_scales, out_quats, out_opac, out_conf,
           out_depth, out_cell, out_inst):  # pragma: no cover - jitted
    H, W = depth.shape
    off = stride // 2
    h = (H - off + stride - 1) // stride
    w = (W - off + stride - 1) // stride
    pts = np.zeros((h, w, 3), dtype=np.float32)
    valid = np.zeros((h, w), dtype=np.bool_)
    for r in range(h):
        for c in range(w):
            d = depth[off + r * stride, off + c * stride]
            if np.isfinite(d) and d > dmin and d < dmax:
                valid[r, c] = True
                pts[r, c, 0] = (np.float32(off + c * stride) - cx) / fx * d
                pts[r, c, 1] = (np.float32(off + r * stride) - cy) / fy * d
                pts[r, c, 2] = d
    n_out = 0
    for r in range(h):
        r0 = max(r - 1, 0)
        r1 = min(r + 1, h - 1)
        for c in range(w):
            if not valid[r, c]:
                continue
            c0 = max(c - 1, 0)
            c1 = min(c + 1, w - 1)
            px, py, pz = pts[r, c, 0], pts[r, c, 1], pts[r, c, 2]
            pn = max(math.sqrt(px * px + py * py + pz * pz), 1e-12)
            vx, vy, vz = -px / pn, -py / pn, -pz / pn  # towards the camera
            ok = valid[r, c1] and valid[r, c0] and valid[r1, c] and valid[r0, c]
            nx, ny, nz = vx, vy, vz
            if ok:
                ax = pts[r, c1, 0] - pts[r, c0, 0]
                ay = pts[r, c1, 1] - pts[r, c0, 1]
                az = pts[r, c1, 2] - pts[r, c0, 2]
                bx = pts[r1, c, 0] - pts[r0, c, 0]
                by = pts[r1, c, 1] - pts[r0, c, 1]
                bz = pts[r1, c, 2] - pts[r0, c, 2]
                cxn = ay * bz - az * by
                cyn = az * bx - ax * bz
                czn = ax * by - ay * bx
                nn = math.sqrt(cxn * cxn + cyn * cyn + czn * czn)
                if nn > 1e-12:
                    nx, ny, nz = cxn / nn, cyn / nn, czn / nn
            if nx * px + ny * py + nz * pz > 0:
                nx, ny, nz = -nx, -ny, -nz
            i = n_out
            n_out += 1
            for k in range(3):
                out_means[i, k] = R[k, 0] * px + R[k, 1] * py + R[k, 2] * pz + t[k]
            # mean colour of the stride x stride block
            acc0 = 0.0
            acc1 = 0.0
            acc2 = 0.0
            cnt = 0
            for yy in range(r * stride, min(r * stride + stride, H)):
                for xx in range(c * stride, min(c * stride + stride, W)):
                    acc0 += rgb[yy, xx, 0]
                    acc1 += rgb[yy, xx, 1]
                    acc2 += rgb[yy, xx, 2]
                    cnt += 1
            out_colors[i, 0] = acc0 / cnt / 255.0
            out_colors[i, 1] = acc1 / cnt / 255.0
            out_colors[i, 2] = acc2 / cnt / 255.0
            fp = 0.5 * stride * pz / focal
            out_scales[i, 0] = fp
            out_scales[i, 1] = fp
            out_scales[i, 2] = max(fp * thickness, noise_a + noise_b * pz * pz)
            # shortest rotation +z -> a = -n, then the pose rotation: q = qp * qz
            ax_, ay_, az_ = -nx, -ny, -nz
            zw, zx, zy, zz = 1.0 + az_, -ay_, ax_, 0.0
            zn = math.sqrt(zw * zw + zx * zx + zy * zy)
            if zn > 1e-6:
                zw, zx, zy = zw / zn, zx / zn, zy / zn
            else:
                zw, zx, zy, zz = 0.0, 1.0, 0.0, 0.0
            out_quats[i, 0] = qp[0] * zw - qp[1] * zx - qp[2] * zy - qp[3] * zz
            out_quats[i, 1] = qp[0] * zx + qp[1] * zw + qp[2] * zz - qp[3] * zy
            out_quats[i, 2] = qp[0] * zy - qp[1] * zz + qp[2] * zw + qp[3] * zx
            out_quats[i, 3] = qp[0] * zz + qp[1] * zy - qp[2] * zx + qp[3] * zw
            out_opac[i] = opacity
            cos = abs(nx * vx + ny * vy + nz * vz)
            om = cos / (1.0 + (pz / conf_depth) ** 2)
            out_conf[i] = min(max(om, min_conf), 1.0)
            out_depth[i] = pz
            out_cell[i] = r * w + c
            out_inst[i] = ids[off + r * stride, off + c * stride] if has_ids else -1
    return n_out, h, w


def local_gaussians_cpu(frame, config):
    """Same result as ``gaussians.local_gaussians`` on the CPU (see there for the rules)."""
    from .gaussians import LocalGaussians
    from .geometry import quaternion_from_matrix

    depth = frame.depth.numpy()
    H, W = depth.shape
    s = config.stride
    off = s // 2
    n_max = ((H - off + s - 1) // s) * ((W - off + s - 1) // s)
    f32 = np.float32
    means, colors, scales = (np.empty((n_max, 3), f32) for _ in range(3))
    quats = np.empty((n_max, 4), f32)
    opac, conf, dl = (np.empty(n_max, f32) for _ in range(3))
    cell, inst = np.empty(n_max, np.int64), np.empty(n_max, np.int64)
    pose = frame.pose.to(torch.float32)
    R = pose[:3, :3]
    qp = quaternion_from_matrix(R[None])[0].numpy()
    ids = frame.instance_ids.numpy() if frame.instance_ids is not None else np.zeros((1, 1), np.int64)
    K = frame.intrinsics
    n, h, w = _local(
        depth, frame.rgb.numpy(), ids, frame.instance_ids is not None, s, f32(K.fx), f32(K.fy), f32(K.cx), f32(K.cy),
        np.ascontiguousarray(R.numpy()), np.ascontiguousarray(pose[:3, 3].numpy()), qp,
        f32(config.depth_min), f32(config.depth_max), f32(0.5 * (K.fx + K.fy)), f32(config.thickness_ratio),
        f32(config.depth_noise[0]), f32(config.depth_noise[1]),
        f32(config.opacity), f32(config.confidence_depth), f32(config.min_confidence),
        means, colors, scales, quats, opac, conf, dl, cell, inst,
    )
    t = torch.from_numpy
    return LocalGaussians(
        means=t(means[:n]), colors=t(colors[:n]), scales=t(scales[:n]), quats=t(quats[:n]),
        opacities=t(opac[:n]), confidence=t(conf[:n]), depth=t(dl[:n]), cell=t(cell[:n]), instance=t(inst[:n]),
        grid=(h, w),
    )
