"""CPU rasterizer: numba kernels for projection, depth sort, tile binning and front-to-back compositing.

1. ``_project``: the EWA projection of :func:`~embodiedsplat.render.projection.project`, the same
   formulas in float64, parallel over Gaussians (torch's batched 2x3 matmuls are slow on CPU); it
   also writes each Gaussian's sort key (the bits of its float32 depth, :data:`NO_KEY` if culled).
2. ``_sort_bin``: one stable LSD radix sort of the visible Gaussians by those keys (ties keep index
   order) and a stable counting sort of the (Gaussian, tile) intersections by tile: every tile's
   list of record indices comes out depth-sorted, with no per-tile sort. Each pass runs in chunks
   over numba's threads (the result does not depend on the chunking).
3. ``_composite``: in parallel over tiles (handed out one at a time, their costs are uneven):
   Gaussian by Gaussian front to back (the next records prefetched), 8 pixels of a tile row per
   SIMD step (:func:`_row_lanes`), only over the rows of its footprint box inside the tile that are
   still compositing (a 16-bit live mask per tile row skips finished row segments), with 3DGS's
   rules (alpha clamp 0.99, skip alpha < 1/255, a pixel stops before T would drop below 1e-4),
   keeping the top-k rendering weights ``T_i alpha_i`` per pixel when asked and combining the
   per-Gaussian values of those top-k. A tile ends when all its pixels have stopped. Each pixel sees
   exactly the sequence a per-pixel walk over the sorted list would. ``exp`` is a polynomial
   (relative error <= 2.5e-7), so values differ from a libm ``expf`` walk by a few float32 ulp.
"""

from __future__ import annotations

import contextlib
import math
import threading

import numba
import numpy as np
import torch
from llvmlite import ir
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic

from ..frame import Intrinsics
from .projection import ALPHA_MAX, ALPHA_MIN, SIGMA_CUTOFF2, T_MIN, Projected, num_tiles

_WORKQUEUE_LOCK = threading.Lock()
"""numba's fallback 'workqueue' threading layer is not thread-safe (omp and tbb are): calls are
serialised only when that layer is the one in use."""


def _run(kernel, *args):
    """Call a parallel kernel, serialised when the threading layer is (or may be) 'workqueue'."""
    try:
        layer = numba.threading_layer()
    except ValueError:  # no parallel kernel ran yet in this process
        layer = numba.config.THREADING_LAYER
    with _WORKQUEUE_LOCK if layer in ("workqueue", "default") else contextlib.nullcontext():
        return kernel(*args)


REC = 16
"""Floats per packed screen-space Gaussian (one 64-byte cache line): x, y, conic a, b, c, opacity,
r2, z, r, g, b, bbox x0, y0, x1, y1, pad. Compositing touches Gaussians in random order; one record
per Gaussian costs one cache miss instead of seven."""


NO_KEY = np.uint32(0xFFFFFFFF)
"""Sort key of a culled Gaussian (a visible one's is the bit pattern of its float32 z > 0)."""


@intrinsic
def _f32_bits(typingctx, x):
    """float32 -> its uint32 bit pattern (an LLVM bitcast)."""
    sig = types.uint32(types.float32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return sig, codegen


@njit(parallel=True, cache=True, nogil=True)
def _keys(depth, bbox, key):  # pragma: no cover - compiled
    """key[i] = bits of depth[i] (float32 > 0), NO_KEY where bbox[i] is empty (a torch projection)."""
    for i in prange(depth.shape[0]):
        key[i] = _f32_bits(depth[i]) if bbox[i, 0] <= bbox[i, 2] else np.uint32(0xFFFFFFFF)  # NO_KEY


@njit(parallel=True, cache=True, nogil=True)
def _project(
    means, quats, scales, opac, colors, V, fx, fy, cx, cy, width, height, near, far, eps2d, rec, bbox, key,
):  # pragma: no cover - compiled
    m = means.shape[0]
    tan_x = 0.5 * width / fx
    tan_y = 0.5 * height / fy
    lx0 = -(cx / fx + 0.3 * tan_x)
    lx1 = (width - cx) / fx + 0.3 * tan_x
    ly0 = -(cy / fy + 0.3 * tan_y)
    ly1 = (height - cy) / fy + 0.3 * tan_y
    big = 4.0 * max(width, height) + 16.0
    r2_full = math.exp(0.5 * SIGMA_CUTOFF2) * (1.0 + 1e-6)  # 255 o above this: r2 = SIGMA_CUTOFF2, no log
    for i in prange(m):
        vis = False
        px, py, pz = np.float64(means[i, 0]), np.float64(means[i, 1]), np.float64(means[i, 2])
        x = V[0, 0] * px + V[0, 1] * py + V[0, 2] * pz + V[0, 3]
        y = V[1, 0] * px + V[1, 1] * py + V[1, 2] * pz + V[1, 3]
        z = V[2, 0] * px + V[2, 1] * py + V[2, 2] * pz + V[2, 3]
        o = np.float64(opac[i])
        if z > near and z < far and 255.0 * o > 1.0:
            r2 = SIGMA_CUTOFF2 if 255.0 * o > r2_full else min(2.0 * math.log(255.0 * o), SIGMA_CUTOFF2)
            qw, qx = np.float64(quats[i, 0]), np.float64(quats[i, 1])
            qy, qz = np.float64(quats[i, 2]), np.float64(quats[i, 3])
            qn = 1.0 / max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
            qw, qx, qy, qz = qw * qn, qx * qn, qy * qn, qz * qn
            R00 = 1 - 2 * (qy * qy + qz * qz)
            R01 = 2 * (qx * qy - qw * qz)
            R02 = 2 * (qx * qz + qw * qy)
            R10 = 2 * (qx * qy + qw * qz)
            R11 = 1 - 2 * (qx * qx + qz * qz)
            R12 = 2 * (qy * qz - qw * qx)
            R20 = 2 * (qx * qz - qw * qy)
            R21 = 2 * (qy * qz + qw * qx)
            R22 = 1 - 2 * (qx * qx + qy * qy)
            iz = 1.0 / z
            u = min(max(x * iz, lx0), lx1)
            v = min(max(y * iz, ly0), ly1)
            j00, j02 = fx * iz, -fx * u * iz
            j11, j12 = fy * iz, -fy * v * iz
            # JW: 2x3
            a0 = j00 * V[0, 0] + j02 * V[2, 0]
            a1 = j00 * V[0, 1] + j02 * V[2, 1]
            a2 = j00 * V[0, 2] + j02 * V[2, 2]
            b0 = j11 * V[1, 0] + j12 * V[2, 0]
            b1 = j11 * V[1, 1] + j12 * V[2, 1]
            b2 = j11 * V[1, 2] + j12 * V[2, 2]
            s0, s1, s2 = np.float64(scales[i, 0]), np.float64(scales[i, 1]), np.float64(scales[i, 2])
            # (JW R) S
            A0 = (a0 * R00 + a1 * R10 + a2 * R20) * s0
            A1 = (a0 * R01 + a1 * R11 + a2 * R21) * s1
            A2 = (a0 * R02 + a1 * R12 + a2 * R22) * s2
            B0 = (b0 * R00 + b1 * R10 + b2 * R20) * s0
            B1 = (b0 * R01 + b1 * R11 + b2 * R21) * s1
            B2 = (b0 * R02 + b1 * R12 + b2 * R22) * s2
            ca = A0 * A0 + A1 * A1 + A2 * A2 + eps2d
            cb = A0 * B0 + A1 * B1 + A2 * B2
            cc = B0 * B0 + B1 * B1 + B2 * B2 + eps2d
            det = ca * cc - cb * cb
            if det > 0 and det < np.inf:
                mx = fx * x * iz + cx
                my = fy * y * iz + cy
                ex = math.sqrt(r2 * ca) * (1 + 1e-4) + 1e-3
                ey = math.sqrt(r2 * cc) * (1 + 1e-4) + 1e-3
                px0 = min(max(math.ceil(mx - ex), -big), big)
                px1 = min(max(math.floor(mx + ex), -big), big)
                py0 = min(max(math.ceil(my - ey), -big), big)
                py1 = min(max(math.floor(my + ey), -big), big)
                if not (px1 < 0 or px0 > width - 1 or py1 < 0 or py0 > height - 1 or px0 > px1 or py0 > py1):
                    vis = True
                    bx0 = int(max(px0, 0))
                    by0 = int(max(py0, 0))
                    bx1 = int(min(px1, width - 1))
                    by1 = int(min(py1, height - 1))
                    bbox[i, 0] = bx0
                    bbox[i, 1] = by0
                    bbox[i, 2] = bx1
                    bbox[i, 3] = by1
                    rec[i, 0] = mx
                    rec[i, 1] = my
                    idet = 1.0 / det
                    rec[i, 2] = cc * idet
                    rec[i, 3] = -cb * idet
                    rec[i, 4] = ca * idet
                    rec[i, 5] = o
                    rec[i, 6] = r2
                    rec[i, 7] = z
                    for k in range(3):
                        rec[i, 8 + k] = colors[i, k]
                    rec[i, 11] = bx0
                    rec[i, 12] = by0
                    rec[i, 13] = bx1
                    rec[i, 14] = by1
                    rec[i, 15] = 0.0
                    key[i] = _f32_bits(np.float32(z))
        if not vis:  # culled: an empty box and a zero record
            bbox[i, 0] = 0
            bbox[i, 1] = 0
            bbox[i, 2] = -1
            bbox[i, 3] = -1
            for k in range(REC):
                rec[i, k] = 0.0
            key[i] = np.uint32(0xFFFFFFFF)  # NO_KEY


@njit(parallel=True, cache=True, nogil=True)
def _scan(means, quats, scales, opac, colors):  # pragma: no cover - compiled
    """Per-row validity code, 0 = fine; see :data:`SCAN_ERRORS`."""
    m = means.shape[0]
    bad = np.zeros(m, np.int8)
    for i in prange(m):
        e = 0
        qn = 0.0
        for k in range(4):
            qn += np.float64(quats[i, k]) ** 2
            if not np.isfinite(quats[i, k]):
                e = 2
        for k in range(3):
            if not np.isfinite(means[i, k]):
                e = 1
            if not np.isfinite(colors[i, k]):
                e = 5
            if not (scales[i, k] >= 0 and scales[i, k] < np.inf):
                e = 3
        if not (opac[i] >= 0 and opac[i] <= 1):
            e = 4
        if e == 0 and qn < 1e-16:
            e = 6
        bad[i] = e
    return bad


SCAN_ERRORS = {
    1: ("means", "contains NaN or inf"),
    2: ("quats", "contains NaN or inf"),
    3: ("scales", "has entries that are negative, NaN or inf, expected linear std-devs >= 0"),
    4: ("opacities", "has entries outside [0, 1] (or NaN), expected opacities, not logits"),
    5: ("colors", "contains NaN or inf"),
    6: ("quats", "has zero-norm rows, expected unit quaternions (w, x, y, z)"),
}


def scan_cpu(means, quats, scales, opacities, colors) -> tuple[str, str, int] | None:
    """First problem among CPU Gaussian arrays as (field, message, row), or None."""
    arrs = [
        np.ascontiguousarray((x if x.dtype in (torch.float32, torch.float64) else x.float()).detach().numpy())
        for x in (means, quats, scales, opacities, colors)
    ]
    bad = _run(_scan, *arrs)
    rows = np.flatnonzero(bad)
    if rows.size == 0:
        return None
    field, msg = SCAN_ERRORS[int(bad[rows[0]])]
    return field, msg, int(rows[0])


def project_cpu(
    means: torch.Tensor,  # [M, 3] float
    quats: torch.Tensor,  # [M, 4] float w, x, y, z
    scales: torch.Tensor,  # [M, 3] float
    opacities: torch.Tensor,  # [M] float
    colors: torch.Tensor,  # [M, 3] float
    viewmat: torch.Tensor,  # [4, 4] world-to-camera
    intrinsics: Intrinsics,
    width: int,
    height: int,
    near: float = 0.01,
    far: float = 100.0,
    eps2d: float = 0.3,
) -> Projected:
    """Numba twin of :func:`~embodiedsplat.render.projection.project` (CPU tensors; float64 inside).

    The result's fields are views of one packed ``[M, REC]`` float32 record (``Projected.packed``).
    """
    def arr(x):
        x = x.detach().cpu()
        if x.dtype not in (torch.float32, torch.float64):
            x = x.float()
        return np.ascontiguousarray(x.numpy())

    M = means.shape[0]
    rec = np.empty((M, REC), np.float32)
    bbox = np.empty((M, 4), np.int32)
    key = np.empty(M, np.uint32)
    _run(
        _project,
        arr(means), arr(quats), arr(scales), arr(opacities), arr(colors),
        np.ascontiguousarray(viewmat.double().numpy()),
        float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy),
        int(width), int(height), float(near), float(far), float(eps2d), rec, bbox, key,
    )
    r = torch.from_numpy(rec)
    return Projected(xy=r[:, 0:2], conic=r[:, 2:5], depth=r[:, 7], r2=r[:, 6], bbox=torch.from_numpy(bbox), packed=r,
                     sort_key=key)


TILE_SHIFT = 4
TILE = 1 << TILE_SHIFT
"""Tile side in pixels (16; a compile-time constant of the kernels: shifts, not divisions)."""


@njit(parallel=True, cache=True, nogil=True)
def _compact(key, nch):  # pragma: no cover - compiled
    """Visible Gaussians in index order: ``(idx [V] int32, key [V] uint32 minus the smallest, span)``
    from ``key`` [M] uint32 (:data:`NO_KEY` = culled); ``nch`` chunks in parallel, then in order."""
    m = key.shape[0]
    cnt = np.zeros(nch + 1, np.int64)
    none = np.uint32(0xFFFFFFFF)  # NO_KEY
    lo = np.full(nch, none, np.uint32)
    hi = np.zeros(nch, np.uint32)
    for c in prange(nch):
        n = 0
        k0 = none
        k1 = np.uint32(0)
        for i in range(c * m // nch, (c + 1) * m // nch):
            k = key[i]
            if k != none:
                n += 1
                if k < k0:
                    k0 = k
                if k > k1:
                    k1 = k
        cnt[c + 1] = n
        lo[c] = k0
        hi[c] = k1
    for c in range(nch):
        cnt[c + 1] += cnt[c]
    nv = cnt[nch]
    kmin = lo.min()
    span = np.uint32(hi.max() - kmin) if nv > 0 else np.uint32(0)
    idx = np.empty(nv, np.int32)
    out = np.empty(nv, np.uint32)
    for c in prange(nch):
        j = cnt[c]
        for i in range(c * m // nch, (c + 1) * m // nch):
            k = key[i]
            if k != none:
                idx[j] = i
                out[j] = k - kmin
                j += 1
    return idx, out, span


@njit(parallel=True, cache=True, nogil=True)
def _radix_pass(key, idx, key2, idx2, shift, hist):  # pragma: no cover - compiled
    """One stable pass by the 11-bit digit at ``shift``: key/idx -> key2/idx2, chunk-parallel
    (``hist`` [nch, 2048] int64 scratch: per-chunk counts, then write positions)."""
    nch = hist.shape[0]
    nv = key.shape[0]
    sh = np.uint32(shift)
    for c in prange(nch):
        for d in range(2048):
            hist[c, d] = 0
        for j in range(c * nv // nch, (c + 1) * nv // nch):
            hist[c, (key[j] >> sh) & np.uint32(2047)] += 1
    acc = 0
    for d in range(2048):  # digit-major, chunk-minor: equal digits keep their order
        for c in range(nch):
            x = hist[c, d]
            hist[c, d] = acc
            acc += x
    for c in prange(nch):
        for j in range(c * nv // nch, (c + 1) * nv // nch):
            d = (key[j] >> sh) & np.uint32(2047)
            p = hist[c, d]
            hist[c, d] = p + 1
            key2[p] = key[j]
            idx2[p] = idx[j]


@njit(parallel=True, cache=True, nogil=True)
def _bin(bbox, idx, tiles_x, n_tiles, nch):  # pragma: no cover - compiled
    """Counting sort of the (Gaussian, tile) pairs by tile, chunk-parallel and stable.

    ``idx`` [V] int32 are the visible Gaussians in depth order, ``bbox`` [M, 4] int32 their pixel
    boxes. Returns ``(start [n_tiles + 1] int64, pos [N] int32)``: tile t's Gaussians are
    ``pos[start[t]:start[t + 1]]`` (indices into bbox), in depth order. Per-chunk counts of the
    depth-ordered list, then write positions tile-major, chunk-minor, so each tile keeps that order.
    """
    nv = idx.shape[0]
    tb = np.empty((nv, 4), np.int32)  # tile box (tx0, ty0, tx1, ty1) in depth order
    cnt = np.zeros((nch, n_tiles), np.int64)
    for c in prange(nch):
        for j in range(c * nv // nch, (c + 1) * nv // nch):
            if j + 4 * PREFETCH < nv:
                _prefetch(bbox, idx[j + 4 * PREFETCH])
            i = idx[j]
            for k in range(4):
                tb[j, k] = bbox[i, k] >> TILE_SHIFT
            for ty in range(tb[j, 1], tb[j, 3] + 1):
                for tx in range(tb[j, 0], tb[j, 2] + 1):
                    cnt[c, ty * tiles_x + tx] += 1
    start = np.zeros(n_tiles + 1, np.int64)
    acc = 0
    for t in range(n_tiles):
        start[t] = acc
        for c in range(nch):
            x = cnt[c, t]
            cnt[c, t] = acc
            acc += x
    start[n_tiles] = acc
    pos = np.empty(acc, np.int32)
    for c in prange(nch):
        for j in range(c * nv // nch, (c + 1) * nv // nch):
            i = idx[j]
            for ty in range(tb[j, 1], tb[j, 3] + 1):
                for tx in range(tb[j, 0], tb[j, 2] + 1):
                    t = ty * tiles_x + tx
                    pos[cnt[c, t]] = i
                    cnt[c, t] += 1
    return start, pos


def _chunks(n_tiles: int) -> int:
    """Chunks of the parallel binning passes: 4 per thread (uneven costs), capped so that the
    per-chunk tile counts ([chunks, n_tiles] int64) stay under 32 MB on huge images."""
    return max(1, min(4 * numba.get_num_threads(), (1 << 22) // max(n_tiles, 1)))


def _sort_bin(key, bbox, tiles_x, n_tiles):
    """Depth-sorted tile lists: ``(tile_start [n_tiles + 1] int64, pos [N] int32)``, tile t's
    Gaussians (indices into the records) being ``pos[tile_start[t]:tile_start[t + 1]]``, front to back.

    ``key`` [M] uint32: the float32 bits of z (> near > 0, so the bits order as the floats do) or
    :data:`NO_KEY` for a culled Gaussian; ``bbox`` [M, 4] int32 pixel boxes. The visible Gaussians
    are sorted once by a stable LSD radix sort of their keys (ties keep index order); the tile lists
    are a stable counting sort of that order by tile. Each tile's list is then exactly the stable
    depth sort of its Gaussians in index order, with no per-tile sort. Every pass runs in chunks
    over numba's threads; the result does not depend on the chunking.
    """
    nch = _chunks(n_tiles)
    idx, k, span = _run(_compact, key, nch)
    nv = idx.shape[0]
    idx2 = np.empty(nv, np.int32)
    k2 = np.empty(nv, np.uint32)
    hist = np.empty((nch, 2048), np.int64)
    shift = 0
    while shift < 32 and (int(span) >> shift) > 0:
        _run(_radix_pass, k, idx, k2, idx2, shift, hist)
        k, k2 = k2, k
        idx, idx2 = idx2, idx
        shift += 11
    start, pos = _run(_bin, bbox, idx, tiles_x, n_tiles, nch)
    return start, pos


@intrinsic
def _prefetch(typingctx, arr, i):
    """Hint the cache to load ``arr[i]`` (a row of a C-contiguous 2-D array, or an element): an
    LLVM ``prefetch``, no fault on any address."""
    sig = types.void(arr, i)

    def codegen(context, builder, signature, args):
        a = context.make_array(signature.args[0])(context, builder, args[0])
        i64 = ir.IntType(64)
        idx = args[1] if args[1].type == i64 else builder.sext(args[1], i64)
        row = builder.mul(idx, builder.extract_value(a.strides, 0))
        ptr = builder.gep(builder.bitcast(a.data, ir.IntType(8).as_pointer()), [row])
        i32 = ir.IntType(32)
        fty = ir.FunctionType(ir.VoidType(), [ir.IntType(8).as_pointer(), i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fty, "llvm.prefetch.p0i8")
        builder.call(fn, [ptr, ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return sig, codegen


PREFETCH = 8
"""Records ahead that compositing asks the cache for (4x that for the binning's box reads): a tile's
list jumps through the records, so every record is otherwise a cache miss."""

LANES = 8
"""Pixels per SIMD step of the compositing kernel (one <8 x float>): the 8 columns from
min(box x0, 8) when the Gaussian's box fits in them, else both halves of the 16-pixel tile row
(measured: 16-lane steps, or steps aligned to the halves, cost 1.1-1.3x more)."""
LANE_MASK = (1 << LANES) - 1

# Offsets (in floats) of the per-tile SoA buffer of _composite: T, r, g, b, z sums, the lane weights,
# then each pixel's k-th largest weight so far (-1 while it holds fewer than k).
_B_T, _B_R, _B_G, _B_B, _B_Z, _B_W, _B_K = 0, 256, 512, 768, 1024, 1280, 1296
_B_SIZE = 1296 + 256


@intrinsic
def _row_lanes(typingctx, buf, p0, px0, mx, dy, ca, cb, cc, o, rr, c0, c1, c2, zg, row):
    """One compositing step of one Gaussian over 8 pixels of a tile row, as <8 x float> ops.

    ``buf`` [_B_SIZE] float32 holds the tile's T and r, g, b, z sums at ``_B_* + p``; the lanes are
    pixels p0 .. p0 + 7 at x = px0 + lane (float32), row offset ``dy = y - my`` (float32); ``row``
    (int64) has bit ``lane`` set where the pixel still composites. Per lane, the scalar rules:
    ``q = ca dx dx + 2 cb dx dy + cc dy dy``, skip ``q > rr``, ``alpha = min(0.99, o exp(-q / 2))``
    (exp as below), skip ``alpha < 1/255``, stop where ``T (1 - alpha) < 1e-4``, else
    add ``w = alpha T`` times colour and depth and set ``T = T (1 - alpha)``. The lane weights go to
    ``buf[_B_W + lane]``. Returns the stopped lanes' bits | (the added lanes whose weight beats the
    pixel's k-th largest, ``buf[_B_K + p]``: the top-k candidates) << 8.
    """
    sig = types.int64(buf, p0, px0, mx, dy, ca, cb, cc, o, rr, c0, c1, c2, zg, row)

    def codegen(context, builder, signature, args):
        buf_v, off, px0_, mx_, dy_, ca_, cb_, cc_, o_, rr_, c0_, c1_, c2_, zg_, row_ = args
        f32 = ir.FloatType()
        i32 = ir.IntType(32)
        i64 = ir.IntType(64)
        f8 = ir.VectorType(f32, LANES)
        i8x = ir.VectorType(i32, LANES)

        def splat(v, ty=f8):
            x = builder.insert_element(ir.Constant(ty, ir.Undefined), v, ir.Constant(i32, 0))
            return builder.shuffle_vector(x, x, ir.Constant(ir.VectorType(i32, LANES), [0] * LANES))

        def const(v, ty=f8):
            return ir.Constant(ty, [float(np.float32(v)) if ty is f8 else int(v)] * LANES)

        data = context.make_array(signature.args[0])(context, builder, buf_v).data

        def ptr(base):
            return builder.bitcast(builder.gep(data, [builder.add(off, ir.Constant(i64, base))]), f8.as_pointer())

        dx = builder.fsub(builder.fadd(splat(px0_), ir.Constant(f8, [float(l) for l in range(LANES)])), splat(mx_))
        dyv = splat(dy_)
        q = builder.fadd(
            builder.fadd(
                builder.fmul(builder.fmul(splat(ca_), dx), dx),
                builder.fmul(builder.fmul(builder.fmul(const(2.0), splat(cb_)), dx), dyv),
            ),
            builder.fmul(builder.fmul(splat(cc_), dyv), dyv),
        )
        # exp(x), x = max(-q / 2, -20): Cody-Waite reduction by ln 2 (n = round(x / ln 2)), the Cephes
        # degree-5 polynomial on |r| <= ln(2) / 2, 2^n from the exponent bits; relative error <= 2.5e-7
        # (a few ulp), exp(0) = 1 exactly. numba has no vector exp, hence the explicit lanes.
        x = builder.fmul(const(-0.5), q)
        x = builder.select(builder.fcmp_ordered("<", x, const(-20.0)), const(-20.0), x)
        floor = cgutils.get_or_insert_function(builder.module, ir.FunctionType(f8, [f8]), f"llvm.floor.v{LANES}f32")
        n = builder.call(floor, [builder.fadd(builder.fmul(x, const(1.44269504)), const(0.5))])
        r = builder.fsub(builder.fsub(x, builder.fmul(n, const(0.693359375))), builder.fmul(n, const(-2.12194440e-4)))
        p = const(1.9875691500e-4)
        for c in (1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2, 1.6666665459e-1, 5.0000001201e-1):
            p = builder.fadd(builder.fmul(p, r), const(c))
        e = builder.fadd(builder.fadd(builder.fmul(p, builder.fmul(r, r)), r), const(1.0))
        scale = builder.bitcast(builder.shl(builder.add(builder.fptosi(n, i8x), const(127, i8x)), const(23, i8x)), f8)
        a = builder.fmul(splat(o_), builder.fmul(e, scale))
        alpha = builder.select(builder.fcmp_ordered("<", a, const(ALPHA_MAX)), a, const(ALPHA_MAX))
        t_ptr = ptr(_B_T)
        tp = builder.load(t_ptr, align=4)
        tn = builder.fmul(tp, builder.fsub(const(1.0), alpha))
        bits = builder.and_(splat(builder.trunc(row_, i32), i8x), ir.Constant(i8x, [1 << l for l in range(LANES)]))
        on = builder.icmp_unsigned("!=", bits, const(0, i8x))
        on = builder.and_(on, builder.fcmp_ordered("<=", q, splat(rr_)))
        on = builder.and_(on, builder.fcmp_ordered(">=", alpha, const(ALPHA_MIN)))
        stop = builder.and_(on, builder.fcmp_ordered("<", tn, const(T_MIN)))
        inc = builder.and_(on, builder.fcmp_ordered(">=", tn, const(T_MIN)))
        w = builder.fmul(alpha, tp)
        for base, c in ((_B_R, c0_), (_B_G, c1_), (_B_B, c2_), (_B_Z, zg_)):
            pc = ptr(base)
            v = builder.load(pc, align=4)
            builder.store(builder.select(inc, builder.fadd(v, builder.fmul(w, splat(c))), v), pc, align=4)
        builder.store(builder.select(inc, tn, tp), t_ptr, align=4)
        wp = builder.bitcast(builder.gep(data, [ir.Constant(i64, _B_W)]), f8.as_pointer())
        builder.store(w, wp, align=4)
        ib = ir.IntType(LANES)
        cand = builder.and_(inc, builder.fcmp_ordered(">", w, builder.load(ptr(_B_K), align=4)))
        sb = builder.zext(builder.bitcast(stop, ib), i64)
        nb = builder.zext(builder.bitcast(cand, ib), i64)
        return builder.or_(sb, builder.shl(nb, ir.Constant(i64, LANES)))

    return sig, codegen


@njit(parallel=True, cache=True, nogil=True)
def _composite(
    start, gids, tiles_x, width, height, rec, topk, vals,
    out_rgb, out_depth, out_alpha, out_ids, out_w, out_vals,
):  # pragma: no cover - compiled
    n_tiles = start.shape[0] - 1
    tile = TILE
    P = tile * tile
    kk = max(topk, 1)
    nc = vals.shape[1]
    for t in prange(n_tiles):
        s = start[t]
        n = start[t + 1] - s
        if n == 0:
            continue  # outputs are pre-filled with "nothing"
        x0 = (t % tiles_x) * tile
        y0 = (t // tiles_x) * tile
        x1 = min(x0 + tile, width) - 1
        y1 = min(y0 + tile, height) - 1
        npix = (x1 - x0 + 1) * (y1 - y0 + 1)
        buf = np.zeros(_B_SIZE, np.float32)  # T, r, g, b, z sums (SoA, _B_*), lane weights
        buf[_B_T:_B_T + P] = 1.0
        buf[_B_K:_B_K + P] = -1.0
        live = np.zeros(tile, np.uint32)  # per tile row: bit (px - x0) set while that pixel composites
        for r in range(y1 - y0 + 1):
            live[r] = np.uint32((1 << (x1 - x0 + 1)) - 1)
        kw = np.zeros((P, kk), np.float32)
        kid = np.full((P, kk), -1, np.int32)
        nk = np.zeros(P, np.int32)
        ndone = 0
        for j in range(n):
            if j + PREFETCH < n:
                _prefetch(rec, gids[s + j + PREFETCH])
            g = gids[s + j]
            r = rec[g]
            mx, my, ca, cb, cc, o, rr, zg = r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7]
            c0, c1, c2 = r[8], r[9], r[10]
            gx0 = max(int(r[11]), x0) - x0
            gy0 = max(int(r[12]), y0)
            gx1 = min(int(r[13]), x1) - x0
            gy1 = min(int(r[14]), y1)
            cols = np.uint32(((1 << (gx1 + 1)) - 1) ^ ((1 << gx0) - 1))
            # lanes l0 .. l0 + 7 when the box's columns fit in them, else 0 .. 7 and 8 .. 15
            l0 = min(gx0, TILE - LANES) if gx1 - gx0 < LANES else 0
            for py in range(gy0, gy1 + 1):
                row = live[py - y0] & cols
                if row == 0:
                    continue  # every pixel of this row segment has stopped
                dy = np.float32(py) - my
                base = (py - y0) * tile
                for h in range(l0, gx1 + 1, LANES):
                    rb = (row >> np.uint32(h)) & np.uint32(LANE_MASK)
                    if rb == 0:
                        continue
                    m = _row_lanes(buf, base + h, np.float32(x0 + h), mx, dy, ca, cb, cc, o, rr, c0, c1, c2, zg,
                                   np.int64(rb))
                    stop = np.uint32(m & LANE_MASK)
                    if stop != 0:
                        live[py - y0] &= ~(stop << np.uint32(h))
                        while stop != 0:
                            stop &= stop - np.uint32(1)
                            ndone += 1
                    inc = m >> LANES
                    while topk > 0 and inc != 0:
                        lane = 0
                        while ((inc >> lane) & 1) == 0:
                            lane += 1
                        inc &= inc - 1
                        p = base + h + lane
                        w = buf[_B_W + lane]  # > the k-th largest (or fewer than k so far)
                        # insertion into the descending top-k list (ties keep the front-most)
                        pos = nk[p] if nk[p] < topk else topk - 1
                        while pos > 0 and kw[p, pos - 1] < w:
                            kw[p, pos] = kw[p, pos - 1]
                            kid[p, pos] = kid[p, pos - 1]
                            pos -= 1
                        kw[p, pos] = w
                        kid[p, pos] = g
                        if nk[p] < topk:
                            nk[p] += 1
                        if nk[p] == topk:
                            buf[_B_K + p] = kw[p, topk - 1]
            if ndone == npix:
                break
        for py in range(y0, y1 + 1):
            for px in range(x0, x1 + 1):
                p = (py - y0) * tile + (px - x0)
                out_rgb[py, px, 0] = buf[_B_R + p]
                out_rgb[py, px, 1] = buf[_B_G + p]
                out_rgb[py, px, 2] = buf[_B_B + p]
                out_depth[py, px] = buf[_B_Z + p]
                out_alpha[py, px] = np.float32(1.0) - buf[_B_T + p]
                ws = np.float32(0.0)
                for k in range(nk[p]):
                    out_ids[py, px, k] = kid[p, k]
                    out_w[py, px, k] = kw[p, k]
                    ws += kw[p, k]
                if nc > 0 and nk[p] > 0:
                    ws = max(ws, np.float32(1e-12))
                    for k in range(nk[p]):
                        wn = kw[p, k] / ws
                        for c in range(nc):
                            out_vals[py, px, c] += vals[kid[p, k], c] * wn


def rasterize_cpu(
    proj: Projected,
    opacities: torch.Tensor,  # [M] float32
    colors: torch.Tensor,  # [M, 3] float32
    width: int,
    height: int,
    topk: int = 0,
    values: torch.Tensor | None = None,  # [M, C] float32 per-Gaussian values (needs topk > 0)
):
    """Composite projected Gaussians on the CPU (16x16 tiles, :data:`TILE`).

    Returns ``(rgb [H, W, 3], depth_sum [H, W], alpha [H, W], ids [H, W, k] int32, w [H, W, k],
    vals [H, W, C])`` as float32 CPU tensors, without background; ``depth_sum`` is sum_i w_i z_i
    (not normalised), ids are -1 past the available contributors, ``k = topk`` (0-width when
    ``topk == 0``); ``vals`` is the top-k weights renormalised to sum 1 times ``values`` of those
    Gaussians (supp. B.2), 0 where none contributes, and None without ``values``.
    """
    tiles_x, tiles_y = num_tiles(width, height, TILE)
    rec = proj.packed
    if rec is None:  # a torch projection: pack it
        b = proj.bbox.cpu().float()
        rec = torch.cat(
            [proj.xy.cpu(), proj.conic.cpu(), opacities.cpu()[:, None], proj.r2.cpu()[:, None],
             proj.depth.cpu()[:, None], colors.cpu(), b, torch.zeros_like(b[:, :1])], dim=1,
        )
    rec = np.ascontiguousarray(rec.to(torch.float32).numpy())
    bbox = np.ascontiguousarray(proj.bbox.cpu().numpy())
    key = proj.sort_key
    if key is None:
        key = np.empty(rec.shape[0], np.uint32)
        _run(_keys, np.ascontiguousarray(rec[:, 7]), bbox, key)
    start, pos = _sort_bin(key, bbox, tiles_x, tiles_x * tiles_y)
    rgb = np.zeros((height, width, 3), np.float32)
    dsum = np.zeros((height, width), np.float32)
    alpha = np.zeros((height, width), np.float32)
    ids = np.full((height, width, topk), -1, np.int32)
    w = np.zeros((height, width, topk), np.float32)
    if values is None:
        vals = np.zeros((0, 0), np.float32)
    else:
        vals = np.ascontiguousarray(values.detach().cpu().to(torch.float32).numpy())
    out_vals = np.zeros((height, width, vals.shape[1]), np.float32)
    with numba.parallel_chunksize(1):  # tiles are very uneven: hand them out one by one
        _run(_composite, start, pos, tiles_x, width, height, rec, int(topk), vals,
             rgb, dsum, alpha, ids, w, out_vals)
    t = torch.from_numpy
    return t(rgb), t(dsum), t(alpha), t(ids), t(w), (None if values is None else t(out_vals))
