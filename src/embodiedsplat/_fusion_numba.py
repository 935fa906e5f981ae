"""numba kernels of ``fusion`` (the torch code there is the reference and the CUDA path).

* :func:`zbuffer_numba`: ``fusion.project_to_grid`` + ``fusion.nearest_per_cell`` in one pass.
  Tie rule, as in the reference: among Gaussians at the same minimum depth of a cell the largest
  id owns it. With the map's block boxes (``fusion.BlockBounds``) it skips the blocks of
  ``CULL_BLOCK`` rows whose box lies outside the frame's frustum (a conservative test: the result is
  the same, bit for bit, as without it).
* :func:`broader_pairs_numba`: ``fusion.broader_fusion_pairs``, the pairs sorted by global id.
* :func:`fuse_pairs_numba`: eq. 2a / 2b for the geometry of the pairs, in place.

Serial on purpose: ~1 ms for 60K pairs; a second spinning thread pool next to torch's costs more
than it gains on a loaded machine. Arrays are zero-copy numpy views of CPU float32 tensors.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch


_BLOCK = 2048
"""Gaussians per block of the z-buffer: the block's cells and depths stay in L1 between its two passes."""


@numba.njit(cache=True, nogil=True, boundscheck=False, error_model="numpy")
def _project_block(flat, n, R, t, fx, fy, cx, cy, off, sd, h, w, cells, zs, inv_sd):  # pragma: no cover - jitted
    # ``flat``: the block's [n * 3] centres (a view starting at the block: an offset index stops LLVM
    # from vectorising). Branch-free so that LLVM vectorises it (error_model="numpy": x / 0 is inf, no Python check);
    # the arithmetic is that of the one-pass loop it replaced, op for op, so the cells are the same.
    r00, r10, r20, r01, r11, r21, r02, r12, r22 = R[0, 0], R[1, 0], R[2, 0], R[0, 1], R[1, 1], R[2, 1], R[0, 2], R[1, 2], R[2, 2]
    t0, t1, t2 = t[0], t[1], t[2]
    fw, fh = np.float32(w), np.float32(h)
    for j in range(n):
        g3 = j * 3
        dx = flat[g3] - t0
        dy = flat[g3 + 1] - t1
        dz = flat[g3 + 2] - t2
        # camera = R^T (x - t)
        x = r00 * dx + r10 * dy + r20 * dz
        y = r01 * dx + r11 * dy + r21 * dz
        z = r02 * dx + r12 * dy + r22 * dz
        u = fx * x / z + cx
        v = fy * y / z + cy
        if inv_sd > 0.0:  # a power-of-two stride: x * (1 / sd) == x / sd exactly, and far cheaper
            col = np.rint(np.float32((u - off) * inv_sd))  # np.rint = np.round with 0 decimals (half to even)
            row = np.rint(np.float32((v - off) * inv_sd))
        else:
            col = np.rint(np.float32((u - off) / sd))
            row = np.rint(np.float32((v - off) / sd))
        ok = (z > 1e-6) & (col >= 0) & (col < fw) & (row >= 0) & (row < fh)
        cells[j] = np.int32(row) * np.int32(w) + np.int32(col) if ok else np.int32(-1)  # -1: not on the grid
        zs[j] = z


@numba.njit(cache=True, nogil=True)
def _zbuffer(means, R, t, fx, fy, cx, cy, stride, h, w, zmin, owner):  # pragma: no cover - jitted
    # per block: the vectorised projection, then the scalar scatter into the z-buffer
    M = means.shape[0]
    flat = means.reshape(-1)
    off, sd = np.float64(stride // 2), np.float64(stride)
    inv_sd = 1.0 / sd if stride & (stride - 1) == 0 else 0.0  # 1 / sd exact for a power of two
    cells = np.empty(_BLOCK, dtype=np.int32)
    zs = np.empty(_BLOCK, dtype=np.float32)
    for b0 in range(0, M, _BLOCK):
        n = min(_BLOCK, M - b0)
        _project_block(flat[3 * b0 : 3 * (b0 + n)], n, R, t, fx, fy, cx, cy, off, sd, h, w, cells, zs, inv_sd)
        for j in range(n):
            c = cells[j]
            # the tie rule of fusion.nearest_per_cell (equal depth -> the largest id): ids rise
            # through the loop, so a later Gaussian at the same depth takes the cell
            if c >= 0 and zs[j] <= zmin[c]:
                zmin[c] = zs[j]
                owner[c] = b0 + j


def zbuffer_numba(means: torch.Tensor, cam_to_world: torch.Tensor, intrinsics, grid, stride: int,
                  boxes: np.ndarray | None = None):
    """(zmin [h*w] float32, owner [h*w] int64) of CPU float32 ``means`` [M, 3]; see ``fusion.zbuffer``.
    ``boxes``: [>= ceil(M / CULL_BLOCK), 6] float32 up-to-date block boxes (``fusion.BlockBounds``): the
    blocks outside the frustum are skipped (the same result)."""
    h, w = grid
    zmin = np.full(h * w, np.inf, dtype=np.float32)
    owner = np.full(h * w, -1, dtype=np.int64)
    T = cam_to_world.to(torch.float32).numpy()
    R, t = np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])
    f32 = np.float32
    K = (f32(intrinsics.fx), f32(intrinsics.fy), f32(intrinsics.cx), f32(intrinsics.cy))
    if boxes is None:
        _zbuffer(means.contiguous().numpy(), R, t, *K, stride, h, w, zmin, owner)
    else:
        planes = frustum_planes(R, t, intrinsics, grid, stride)
        _zbuffer_culled(means.contiguous().numpy(), boxes, planes, float(np.abs(t).max()), R, t, *K, stride, h, w,
                        zmin, owner)
    return torch.from_numpy(zmin), torch.from_numpy(owner)


CULL_SHIFT = 8
CULL_BLOCK = 1 << CULL_SHIFT
"""Rows per block of the frustum cull (``fusion.BlockBounds``): a block's box is tested, then its rows
projected as one block of the z-buffer (CULL_BLOCK <= _BLOCK)."""

_CULL_SLACK_PX = 1.0
"""Pixels by which the cull widens the grid's bounds: far more than the float32 rounding of u, v."""

_CULL_EPS = 1e-5
"""Relative widening of a block's box in the cull (x (1 + the largest |coordinate| of box and camera)):
~40x the float32 rounding of the camera transform, so no Gaussian the projection puts on the grid lies
in a skipped block."""


@numba.njit(cache=True, nogil=True)
def _grow_boxes(means, rows, limit, boxes):  # pragma: no cover - jitted
    # widen the box of each row's block (rows < limit) to hold the row's centre (NaN coordinates are
    # left out: a row with one is never on the grid, its z is NaN)
    for k in range(rows.shape[0]):
        r = rows[k]
        if r < 0 or r >= limit:
            continue
        b = r >> CULL_SHIFT
        for a in range(3):
            x = means[r, a]
            if x < boxes[b, a]:
                boxes[b, a] = x
            if x > boxes[b, 3 + a]:
                boxes[b, 3 + a] = x


@numba.njit(cache=True, nogil=True)
def _refresh_boxes(means, first_block, boxes):  # pragma: no cover - jitted
    # exact per-coordinate min / max of the rows of every block from ``first_block`` on
    M = means.shape[0]
    for b in range(first_block, (M + CULL_BLOCK - 1) >> CULL_SHIFT):
        lo0 = lo1 = lo2 = np.float32(np.inf)
        hi0 = hi1 = hi2 = np.float32(-np.inf)
        for r in range(b << CULL_SHIFT, min((b + 1) << CULL_SHIFT, M)):
            x, y, z = means[r, 0], means[r, 1], means[r, 2]
            if x < lo0:
                lo0 = x
            if x > hi0:
                hi0 = x
            if y < lo1:
                lo1 = y
            if y > hi1:
                hi1 = y
            if z < lo2:
                lo2 = z
            if z > hi2:
                hi2 = z
        boxes[b, 0], boxes[b, 1], boxes[b, 2] = lo0, lo1, lo2
        boxes[b, 3], boxes[b, 4], boxes[b, 5] = hi0, hi1, hi2


def grow_boxes(means: torch.Tensor, rows: torch.Tensor, limit: int, boxes: np.ndarray) -> None:
    """Widen the boxes [blocks, 6] (min xyz, max xyz) of the blocks of ``rows`` [k] int64 (those < ``limit``)
    to hold their centres in ``means`` [M, 3] CPU float32."""
    _grow_boxes(means.contiguous().numpy(), rows.contiguous().numpy(), limit, boxes)


def refresh_boxes(means: torch.Tensor, first_block: int, boxes: np.ndarray) -> None:
    """Recompute the exact boxes [blocks, 6] of the blocks >= ``first_block`` of ``means`` [M, 3]."""
    _refresh_boxes(means.contiguous().numpy(), first_block, boxes)


@numba.njit(cache=True, nogil=True)
def _box_may_be_seen(boxes, b, planes, tmax):  # pragma: no cover - jitted
    # False only if the (widened) box lies wholly outside one of the frustum's half-spaces
    lo0, lo1, lo2 = np.float64(boxes[b, 0]), np.float64(boxes[b, 1]), np.float64(boxes[b, 2])
    hi0, hi1, hi2 = np.float64(boxes[b, 3]), np.float64(boxes[b, 4]), np.float64(boxes[b, 5])
    if not (lo0 <= hi0 and lo1 <= hi1 and lo2 <= hi2):
        return False  # a coordinate that is NaN in every row: no row of the block reaches the grid
    big = max(abs(lo0), abs(lo1), abs(lo2), abs(hi0), abs(hi1), abs(hi2))
    if not np.isfinite(big):
        return True  # an infinite coordinate: let the projection decide
    eps = _CULL_EPS * (1.0 + big + tmax)
    lo0 -= eps
    lo1 -= eps
    lo2 -= eps
    hi0 += eps
    hi1 += eps
    hi2 += eps
    for k in range(planes.shape[0]):
        a, b_, c, d = planes[k, 0], planes[k, 1], planes[k, 2], planes[k, 3]
        s = d + (a * hi0 if a > 0 else a * lo0) + (b_ * hi1 if b_ > 0 else b_ * lo1) + (c * hi2 if c > 0 else c * lo2)
        if s < 0.0:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _zbuffer_culled(means, boxes, planes, tmax, R, t, fx, fy, cx, cy, stride, h, w, zmin, owner):  # pragma: no cover - jitted
    # _zbuffer over the blocks whose box may be seen; the rows of a skipped block are all off the grid
    M = means.shape[0]
    flat = means.reshape(-1)
    off, sd = np.float64(stride // 2), np.float64(stride)
    inv_sd = 1.0 / sd if stride & (stride - 1) == 0 else 0.0  # 1 / sd exact for a power of two
    cells = np.empty(CULL_BLOCK, dtype=np.int32)
    zs = np.empty(CULL_BLOCK, dtype=np.float32)
    for b in range((M + CULL_BLOCK - 1) >> CULL_SHIFT):
        if not _box_may_be_seen(boxes, b, planes, tmax):
            continue
        b0 = b << CULL_SHIFT
        n = min(CULL_BLOCK, M - b0)
        _project_block(flat[3 * b0 : 3 * (b0 + n)], n, R, t, fx, fy, cx, cy, off, sd, h, w, cells, zs, inv_sd)
        for j in range(n):
            c = cells[j]
            if c >= 0 and zs[j] <= zmin[c]:  # the tie rule of _zbuffer
                zmin[c] = zs[j]
                owner[c] = b0 + j


def frustum_planes(R: np.ndarray, t: np.ndarray, intrinsics, grid, stride: int) -> np.ndarray:
    """[5, 4] float64 world half-spaces ``a x + b y + c z + d >= 0`` that hold for every point that
    ``_project_block`` puts on the grid (z > 0 and the grid's pixel bounds widened by _CULL_SLACK_PX),
    for the float32 camera ``R`` [3, 3], ``t`` [3] that it projects with."""
    h, w = grid
    off, sd = stride // 2, float(stride)
    fx, fy, cx, cy = (float(np.float32(v)) for v in (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy))
    umin, umax = off - 0.5 * sd - _CULL_SLACK_PX, off + (w - 0.5) * sd + _CULL_SLACK_PX
    vmin, vmax = off - 0.5 * sd - _CULL_SLACK_PX, off + (h - 0.5) * sd + _CULL_SLACK_PX
    cam = np.array([  # camera-space (x, y, z) coefficients; for z > 0, u >= umin <=> fx x + (cx - umin) z >= 0
        [0.0, 0.0, 1.0],
        [fx, 0.0, cx - umin],
        [-fx, 0.0, umax - cx],
        [0.0, fy, cy - vmin],
        [0.0, -fy, vmax - cy],
    ])
    R64, t64 = R.astype(np.float64), t.astype(np.float64)
    normals = cam @ R64.T   # camera = R^T (p - t): a . camera = (R a) . p - (R a) . t
    return np.ascontiguousarray(np.concatenate([normals, -(normals @ t64)[:, None]], 1))


_BUCKET_BITS = 10
"""Bits per digit of the radix sort of the pairs by global id (see :func:`broader_pairs_numba`)."""


@numba.njit(cache=True, nogil=True)
def _broader_pairs(depth, cell, zmin, owner, ratio, delta_min, occ_ratio, occ_max, num_buckets,
                   li, gi):  # pragma: no cover - jitted
    # fusion.broader_fusion_pairs, in float32 as the torch reference computes it
    n = 0
    for i in range(depth.shape[0]):
        c = cell[i]
        m = owner[c]
        if m < 0:
            continue
        d = depth[i]
        diff = d - zmin[c]
        delta = max(ratio * d, delta_min)
        upper = max(occ_ratio * d, occ_max)
        if diff > -delta and diff < upper:
            li[n] = i
            gi[n] = m
            n += 1
    # an LSD radix sort by global id (two counting-sort passes: the low _BUCKET_BITS bits, then the
    # rest), so that the fusion that follows walks the map's rows in ascending order, not at random
    low = (1 << _BUCKET_BITS) - 1
    tmp_li = np.empty(n, dtype=np.int64)
    tmp_gi = np.empty(n, dtype=np.int64)
    counts = np.zeros(low + 2, dtype=np.int64)
    for p in range(n):
        counts[(gi[p] & low) + 1] += 1
    for b in range(low + 1):
        counts[b + 1] += counts[b]
    for p in range(n):
        b = gi[p] & low
        q = counts[b]
        counts[b] = q + 1
        tmp_li[q] = li[p]
        tmp_gi[q] = gi[p]
    counts = np.zeros(num_buckets + 1, dtype=np.int64)
    for p in range(n):
        counts[(tmp_gi[p] >> _BUCKET_BITS) + 1] += 1
    for b in range(num_buckets):
        counts[b + 1] += counts[b]
    out_li = np.empty(n, dtype=np.int64)
    out_gi = np.empty(n, dtype=np.int64)
    for p in range(n):
        b = tmp_gi[p] >> _BUCKET_BITS
        q = counts[b]
        counts[b] = q + 1
        out_li[q] = tmp_li[p]
        out_gi[q] = tmp_gi[p]
    return out_li, out_gi


def broader_pairs_numba(local_depth, local_cell, zmin, owner, config, num_gaussians: int):
    """``fusion.broader_fusion_pairs`` on CPU tensors: the same pairs, sorted by global id instead of
    ordered by local id."""
    N = local_depth.shape[0]
    f32 = np.float32
    li, gi = _broader_pairs(
        local_depth.contiguous().numpy(), local_cell.contiguous().numpy(), zmin.numpy(), owner.numpy(),
        f32(config.fuse_delta_ratio), f32(config.fuse_delta_min), f32(config.fuse_occluded_ratio),
        f32(config.fuse_occluded_max), (num_gaussians >> _BUCKET_BITS) + 1,
        np.empty(N, np.int64), np.empty(N, np.int64),
    )
    return torch.from_numpy(li), torch.from_numpy(gi)


@numba.njit(cache=True, nogil=True, error_model="numpy")  # numpy: no zero check per division (wl + wg > 0)
def _fuse_rows3(li, gi, wl, wg, den, local, glob):  # pragma: no cover - jitted
    for p in range(li.shape[0]):  # eq. 2a for one [., 3] attribute
        i = li[p]
        g = gi[p]
        a = wl[p]
        b = wg[p]
        d = den[p]
        glob[g, 0] = (a * local[i, 0] + b * glob[g, 0]) / d
        glob[g, 1] = (a * local[i, 1] + b * glob[g, 1]) / d
        glob[g, 2] = (a * local[i, 2] + b * glob[g, 2]) / d


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _fuse_pairs(li, gi, l_means, l_colors, l_scales, l_opac, l_quats, l_conf,
                g_means, g_colors, g_scales, g_opac, g_quats, g_conf):  # pragma: no cover - jitted
    # one short loop per attribute rather than one long loop over all: the rows are far apart in memory
    # (a cache miss each), and a short loop body lets the CPU have the misses of many pairs in flight
    # (~10 % faster on the kitchen stream); the arithmetic is that of one loop, op for op
    P = li.shape[0]
    wl = np.empty(P, np.float32)
    wg = np.empty(P, np.float32)
    den = np.empty(P, np.float32)
    for p in range(P):
        wl[p] = l_conf[li[p]]
        wg[p] = g_conf[gi[p]]
        den[p] = wl[p] + wg[p]
    _fuse_geometry(li, gi, wl, wg, den, l_means, l_colors, l_scales, l_opac, l_quats,
                   g_means, g_colors, g_scales, g_opac, g_quats, g_conf)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _fuse_geometry(li, gi, wl, wg, den, l_means, l_colors, l_scales, l_opac, l_quats,
                   g_means, g_colors, g_scales, g_opac, g_quats, g_conf):  # pragma: no cover - jitted
    # eq. 2a / 2b of the pairs, given their confidences wl, wg and den = wl + wg
    P = li.shape[0]
    _fuse_rows3(li, gi, wl, wg, den, l_means, g_means)   # eq. 2a
    _fuse_rows3(li, gi, wl, wg, den, l_colors, g_colors)
    _fuse_rows3(li, gi, wl, wg, den, l_scales, g_scales)
    for p in range(P):
        g_opac[gi[p]] = (wl[p] * l_opac[li[p]] + wg[p] * g_opac[gi[p]]) / den[p]
    for p in range(P):
        i = li[p]
        g = gi[p]
        a = wl[p]
        b = wg[p]
        d = den[p]
        dot = 0.0
        for k in range(4):
            dot += l_quats[i, k] * g_quats[g, k]
        sign = -1.0 if dot < 0 else 1.0
        q0 = (a * sign * l_quats[i, 0] + b * g_quats[g, 0]) / d
        q1 = (a * sign * l_quats[i, 1] + b * g_quats[g, 1]) / d
        q2 = (a * sign * l_quats[i, 2] + b * g_quats[g, 2]) / d
        q3 = (a * sign * l_quats[i, 3] + b * g_quats[g, 3]) / d
        nrm = max(math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3), 1e-12)
        g_quats[g, 0] = q0 / nrm
        g_quats[g, 1] = q1 / nrm
        g_quats[g, 2] = q2 / nrm
        g_quats[g, 3] = q3 / nrm
    for p in range(P):
        g_conf[gi[p]] = den[p]  # eq. 2b


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _fuse_pairs_caches(li, gi, l_entry, l_means, l_colors, l_scales, l_opac, l_quats, l_conf,
                       g_means, g_colors, g_scales, g_opac, g_quats, g_conf, g_sidx, g_sw):  # pragma: no cover - jitted
    # Algorithm 1 on the sparse caches (``_fields_numba._update_caches``, op for op), then _fuse_pairs'
    # loops, with the pairs' confidences and entries gathered once for both
    P = li.shape[0]
    S = g_sidx.shape[1]
    wl = np.empty(P, np.float32)
    wg = np.empty(P, np.float32)
    den = np.empty(P, np.float32)
    for p in range(P):
        wl[p] = l_conf[li[p]]
        wg[p] = g_conf[gi[p]]
        den[p] = wl[p] + wg[p]
    for p in range(P):
        e = l_entry[li[p]]
        if e < 0:  # no new evidence: the cache stays as it is
            continue
        g = gi[p]
        keep = wg[p] / den[p]
        new_w = (wl[p] / den[p]) * wl[p]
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
            g_sidx[g, pos] = e
    _fuse_geometry(li, gi, wl, wg, den, l_means, l_colors, l_scales, l_opac, l_quats,
                   g_means, g_colors, g_scales, g_opac, g_quats, g_conf)


def fuse_pairs_caches_numba(glob: dict, local, li: torch.Tensor, gi: torch.Tensor, entry: torch.Tensor,
                            sem_idx: torch.Tensor, sem_w: torch.Tensor) -> None:
    """``fusion.fuse_pairs_and_caches`` (contiguous CPU tensors: float32 geometry and ``sem_w``, int32
    ``sem_idx``, int64 ``entry`` [N] per local Gaussian)."""
    _fuse_pairs_caches(
        li.numpy(), gi.numpy(), entry.numpy(), local.means.numpy(), local.colors.numpy(), local.scales.numpy(),
        local.opacities.numpy(), local.quats.numpy(), local.confidence.numpy(),
        glob["means"].numpy(), glob["colors"].numpy(), glob["scales"].numpy(), glob["opacities"].numpy(),
        glob["quats"].numpy(), glob["confidence"].numpy(), sem_idx.numpy(), sem_w.numpy(),
    )


def fuse_pairs_numba(glob: dict, local, li: torch.Tensor, gi: torch.Tensor) -> None:
    """In-place ``fusion.fuse_pairs`` on contiguous CPU float32 tensors (``glob``: live-row views)."""
    _fuse_pairs(
        li.numpy(), gi.numpy(), local.means.numpy(), local.colors.numpy(), local.scales.numpy(),
        local.opacities.numpy(), local.quats.numpy(), local.confidence.numpy(),
        glob["means"].numpy(), glob["colors"].numpy(), glob["scales"].numpy(), glob["opacities"].numpy(),
        glob["quats"].numpy(), glob["confidence"].numpy(),
    )


@numba.njit(cache=True, nogil=True)
def _unpaired_morton(cell, li, order, num_cells):  # pragma: no cover - jitted
    # local ids without a pair, visited in ``order`` (the grid's cells in Morton order)
    at = np.full(num_cells, -1, dtype=np.int64)
    for i in range(cell.shape[0]):
        at[cell[i]] = i
    for p in range(li.shape[0]):
        at[cell[li[p]]] = -1
    out = np.empty(cell.shape[0] - li.shape[0], dtype=np.int64)
    n = 0
    for k in range(order.shape[0]):
        i = at[order[k]]
        if i >= 0:
            out[n] = i
            n += 1
    return out[:n]


def unpaired_morton_numba(cell: torch.Tensor, li: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """``fusion.unpaired_in_morton_order`` on CPU tensors (``order``: the grid's cells in Morton order)."""
    return torch.from_numpy(_unpaired_morton(cell.contiguous().numpy(), li.contiguous().numpy(),
                                             order.numpy(), order.shape[0]))


@numba.njit(cache=True, nogil=True)
def _entries(instance, ids, out):  # pragma: no cover - jitted
    for i in range(instance.shape[0]):
        k = instance[i]
        out[i] = ids[k] if k >= 0 else -1


def entries_numba(instance: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
    """``fusion.codebook_entries`` on CPU int64 tensors (``instance`` values in [-1, len(ids)), as the
    frame's checks guarantee)."""
    out = torch.empty_like(instance)
    _entries(instance.contiguous().numpy(), ids.contiguous().numpy(), out.numpy())
    return out
