"""numba kernel of ``gaussians.local_gaussians`` (the torch code there is the reference and the CUDA path).

A pass over the strided grid's rows: unproject, normals by central differences, block colour,
scale, orientation and confidence per valid cell, in the torch reference's order of cells. Arrays
are zero-copy numpy views of CPU tensors. No thread pool (a spinning one next to torch's costs more
than it gains on a loaded machine): :class:`LocalJob` cuts the grid into pieces of rows, each written
at its place in the output, which the caller's threads take in turn (``OnlineMapper(threads=2)``).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch


@numba.njit(cache=True, nogil=True, error_model="numpy")  # numpy: no zero check per division (none is by 0)
def _local(depth, rgb, ids, has_ids, stride, fx, fy, cx, cy, R, t, qp, dmin, dmax, focal, thickness,
           noise_a, noise_b, opacity, conf_depth, min_conf, out_means, out_colors, out_scales, out_quats, out_opac, out_conf,
           out_depth, out_cell, out_inst, first_row, end_row, n_first):  # pragma: no cover - jitted
    # the grid rows [first_row, end_row), their Gaussians written from output row n_first on (the valid
    # cells of the rows before); the point grid of those rows and their neighbour rows is this call's own
    H, W = depth.shape
    off = stride // 2
    h = (H - off + stride - 1) // stride
    w = (W - off + stride - 1) // stride
    base = max(first_row - 1, 0)          # point-grid row of ``pts[0]``
    top = min(end_row + 1, h)
    pts = np.empty((top - base, w, 3), dtype=np.float32)  # read only where ``valid``
    valid = np.zeros((top - base, w), dtype=np.bool_)
    for r in range(base, top):
        for c in range(w):
            d = depth[off + r * stride, off + c * stride]
            if np.isfinite(d) and d > dmin and d < dmax:
                valid[r - base, c] = True
                pts[r - base, c, 0] = (np.float32(off + c * stride) - cx) / fx * d
                pts[r - base, c, 1] = (np.float32(off + r * stride) - cy) / fy * d
                pts[r - base, c, 2] = d
    n_out = n_first
    for r in range(first_row, end_row):
        r0 = max(r - 1, 0) - base
        r1 = min(r + 1, h - 1) - base
        rr = r - base
        for c in range(w):
            if not valid[rr, c]:
                continue
            c0 = max(c - 1, 0)
            c1 = min(c + 1, w - 1)
            px, py, pz = pts[rr, c, 0], pts[rr, c, 1], pts[rr, c, 2]
            pn = max(math.sqrt(px * px + py * py + pz * pz), 1e-12)
            vx, vy, vz = -px / pn, -py / pn, -pz / pn  # towards the camera
            ok = valid[rr, c1] and valid[rr, c0] and valid[r1, c] and valid[r0, c]
            nx, ny, nz = vx, vy, vz
            if ok:
                ax = pts[rr, c1, 0] - pts[rr, c0, 0]
                ay = pts[rr, c1, 1] - pts[rr, c0, 1]
                az = pts[rr, c1, 2] - pts[rr, c0, 2]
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
    return n_out


@numba.njit(cache=True, nogil=True)
def _any_valid_depth(flat, dmin, dmax):  # pragma: no cover - jitted
    for k in range(flat.shape[0]):
        d = flat[k]
        if np.isfinite(d) and d > dmin and d < dmax:
            return True  # almost always within the first row: the check costs microseconds
    return False


@numba.njit(cache=True, nogil=True)
def _count_valid_depth(flat, dmin, dmax):  # pragma: no cover - jitted
    n = 0
    for k in range(flat.shape[0]):
        d = flat[k]
        if np.isfinite(d) and d > dmin and d < dmax:
            n += 1
    return n


def count_valid_depth_numba(depth: torch.Tensor, dmin: float, dmax: float) -> int:
    """``gaussians.count_valid_depth`` on CPU float32 ``depth``: one pass, no [H, W] temporaries."""
    return int(_count_valid_depth(depth.contiguous().reshape(-1).numpy(), np.float32(dmin), np.float32(dmax)))


def any_valid_depth_numba(depth: torch.Tensor, dmin: float, dmax: float) -> bool:
    """``gaussians.any_valid_depth`` on CPU float32 ``depth``: stops at the first valid pixel."""
    return bool(_any_valid_depth(depth.contiguous().reshape(-1).numpy(), np.float32(dmin), np.float32(dmax)))


def pose_quaternion(R: np.ndarray) -> np.ndarray:
    """``geometry.quaternion_from_matrix`` of one float32 rotation ``R`` [3, 3] -> [4] float32 (wxyz), in
    numpy: the same float32 operations in the same order, so the same bits (tests/test_mapper_threads.py
    checks it on random rotations), at a fiftieth of the ~40 small torch calls."""
    m = np.asarray(R, dtype=np.float32)
    one = np.float32(1.0)
    m00, m11, m22 = m[0, 0], m[1, 1], m[2, 2]
    cand = np.array([
        [one + m00 + m11 + m22, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]],
        [m[2, 1] - m[1, 2], one + m00 - m11 - m22, m[0, 1] + m[1, 0], m[0, 2] + m[2, 0]],
        [m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], one - m00 + m11 - m22, m[1, 2] + m[2, 1]],
        [m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], one - m00 - m11 + m22],
    ], dtype=np.float32)
    q = cand[int(np.argmax(np.diagonal(cand)))]   # the best-conditioned candidate (its own diagonal entry)
    nrm = np.sqrt(((q[0] * q[0] + q[1] * q[1]) + q[2] * q[2]) + q[3] * q[3])
    q = q / max(nrm, np.float32(1e-12))
    return -q if q[0] < 0 else q


@numba.njit(cache=True, nogil=True)
def _valid_per_row(depth, stride, dmin, dmax, counts):  # pragma: no cover - jitted
    # valid cells of each grid row (the rule of _local's first pass)
    H, W = depth.shape
    off = stride // 2
    w = (W - off + stride - 1) // stride
    for r in range(counts.shape[0]):
        n = 0
        for c in range(w):
            d = depth[off + r * stride, off + c * stride]
            if np.isfinite(d) and d > dmin and d < dmax:
                n += 1
        counts[r] = n


LOCAL_CHUNK_ROWS = 16
"""Grid rows per piece of :class:`LocalJob` (two threads take pieces in turn)."""


class LocalJob:
    """``gaussians.local_gaussians`` on CPU float32 (see there for the rules), in pieces of
    ``LOCAL_CHUNK_ROWS`` grid rows that one or two threads take in turn (:meth:`work`, the numba kernel
    releases the GIL), each writing its cells' Gaussians at their place in row-major cell order: the
    result is the same bit for bit however the pieces were shared. :meth:`result` gives the
    ``LocalGaussians`` fields as a dict of CPU tensors (the caller builds the dataclass, which keeps this
    module free of an import of ``gaussians``)."""

    def __init__(self, frame, config):
        depth = frame.depth.numpy()
        H, W = depth.shape
        s = config.stride
        off = s // 2
        self.h, self.w = (H - off + s - 1) // s, (W - off + s - 1) // s
        f32 = np.float32
        self.counts = np.empty(self.h, np.int64)
        _valid_per_row(depth, s, f32(config.depth_min), f32(config.depth_max), self.counts)
        self.starts = np.concatenate([[0], np.cumsum(self.counts)])   # [h + 1] first output row of each grid row
        n = int(self.starts[-1])
        self.out = (np.empty((n, 3), f32), np.empty((n, 3), f32), np.empty((n, 3), f32), np.empty((n, 4), f32),
                    np.empty(n, f32), np.empty(n, f32), np.empty(n, f32), np.empty(n, np.int64), np.empty(n, np.int64))
        pose = frame.pose.to(torch.float32)
        R = pose[:3, :3]
        qp = pose_quaternion(R.numpy())
        ids = frame.instance_ids.numpy() if frame.instance_ids is not None else np.zeros((1, 1), np.int64)
        K = frame.intrinsics
        self.args = (
            depth, frame.rgb.numpy(), ids, frame.instance_ids is not None, s, f32(K.fx), f32(K.fy), f32(K.cx), f32(K.cy),
            np.ascontiguousarray(R.numpy()), np.ascontiguousarray(pose[:3, 3].numpy()), qp,
            f32(config.depth_min), f32(config.depth_max), f32(0.5 * (K.fx + K.fy)), f32(config.thickness_ratio),
            f32(config.depth_noise[0]), f32(config.depth_noise[1]),
            f32(config.opacity), f32(config.confidence_depth), f32(config.min_confidence),
        )
        self._pieces = iter(range(0, self.h, LOCAL_CHUNK_ROWS))   # next() is atomic under the GIL

    def work(self) -> None:
        """Take pieces until none is left (from any number of threads)."""
        for r0 in self._pieces:
            r1 = min(r0 + LOCAL_CHUNK_ROWS, self.h)
            if self.starts[r1] > self.starts[r0]:
                _local(*self.args, *self.out, r0, r1, int(self.starts[r0]))

    def result(self) -> dict:
        """The fields, once every piece is done (:meth:`work` returned on every thread that ran it)."""
        t = torch.from_numpy
        means, colors, scales, quats, opac, conf, dl, cell, inst = self.out
        return dict(
            means=t(means), colors=t(colors), scales=t(scales), quats=t(quats), opacities=t(opac),
            confidence=t(conf), depth=t(dl), cell=t(cell), instance=t(inst), grid=(self.h, self.w),
        )


def local_gaussians_numba(frame, config):
    """``gaussians.local_gaussians`` on CPU float32 (see there for the rules), on this thread: the
    ``LocalGaussians`` fields as a dict of CPU tensors."""
    job = LocalJob(frame, config)
    job.work()
    return job.result()
