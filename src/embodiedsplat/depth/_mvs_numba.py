"""numba kernels of the plane sweep (``mvs._zncc_cost`` and ``mvs._box`` are the torch references and the
CUDA path).

``zncc_cost``: for one reference and every plane in one serial pass per plane: the warp of the
reference onto the current view (the projection ``a * d + b`` and a bilinear sample, as
``grid_sample(align_corners=False, padding_mode="zeros")``), the k x k window sums of the warped
luma, its square and its product with the current luma (running sums, float64), and the cost
(1 - ZNCC) / 2. The torch reference makes ~70 passes over [S, h, w] tensors for this; here every
intermediate stays in a few rows of cache.

``box_mean``: the k x k mean of each plane of an [S, h, w] array over the pixels inside the image
(running sums, float64).

Serial on purpose (like ``_gaussians_numba``): a second spinning thread pool next to torch's costs more
than it gains on a loaded machine, and an OpenMP pool would change torch's thread count.
"""

from __future__ import annotations

import numba
import numpy as np
import torch


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _box_plane(x, k, out):  # pragma: no cover - jitted
    """out[h, w] = mean of x[h, w] over each pixel's k x k window inside the image."""
    h, w = x.shape
    p = k // 2
    rows = np.zeros((h, w), dtype=np.float64)
    for r in range(h):
        s = 0.0
        for j in range(min(p, w)):
            s += x[r, j]
        for j in range(w):
            if j + p < w:
                s += x[r, j + p]
            if j - p - 1 >= 0:
                s -= x[r, j - p - 1]
            rows[r, j] = s
    col = np.zeros(w, dtype=np.float64)
    for r in range(min(p, h)):
        for j in range(w):
            col[j] += rows[r, j]
    for r in range(h):
        if r + p < h:
            for j in range(w):
                col[j] += rows[r + p, j]
        if r - p - 1 >= 0:
            for j in range(w):
                col[j] -= rows[r - p - 1, j]
        nr = min(r + p, h - 1) - max(r - p, 0) + 1
        for j in range(w):
            nc = min(j + p, w - 1) - max(j - p, 0) + 1
            out[r, j] = col[j] / (nr * nc)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _box_planes(x, k, out):  # pragma: no cover - jitted
    for s in range(x.shape[0]):
        _box_plane(x[s], k, out[s])


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract", "arcp", "nsz", "reassoc"})
def _warp_plane(ref, a, b, d, p, g, ok):  # pragma: no cover - jitted
    """g[h, w]: ``ref`` (zero-padded by 1 before, 2 after) sampled bilinearly at each pixel's point on the
    plane at depth ``d``; ok: the point is in front and its k x k window (k = 2p + 1) inside the reference."""
    h, w = g.shape
    rh, rw = ref.shape[0] - 3, ref.shape[1] - 3
    lo_x, hi_x, lo_y, hi_y = np.float32(p), np.float32(rw - 1 - p), np.float32(p), np.float32(rh - 1 - p)
    eps = np.float32(1e-6)
    for r in range(h):
        for j in range(w):
            i = r * w + j
            X = a[0, i] * d + b[0]
            Y = a[1, i] * d + b[1]
            Z = a[2, i] * d + b[2]
            iz = np.float32(1.0) / max(Z, eps)
            u = X * iz
            v = Y * iz
            ok[r, j] = (u >= lo_x) & (u <= hi_x) & (v >= lo_y) & (v <= hi_y) & (Z > eps)
            # outside [-1, rw] x [-1, rh] every tap is padding: clamp there (NaN too) and sample branch-free
            u = min(max(u, np.float32(-1.0)), np.float32(rw)) if u == u else np.float32(-1.0)
            v = min(max(v, np.float32(-1.0)), np.float32(rh)) if v == v else np.float32(-1.0)
            fu0 = np.floor(u)
            fv0 = np.floor(v)
            fu = u - fu0
            fv = v - fv0
            u0 = int(fu0) + 1
            v0 = int(fv0) + 1
            top = (1 - fu) * ref[v0, u0] + fu * ref[v0, u0 + 1]
            bot = (1 - fu) * ref[v0 + 1, u0] + fu * ref[v0 + 1, u0 + 1]
            g[r, j] = (1 - fv) * top + fv * bot


_FAST = {"contract", "arcp", "nsz", "reassoc"}  # no nnan / ninf: NaN checks stay
"""fastmath flags of the cost kernel: fused multiply-adds, reciprocals, reordered sums (vectorised loops)."""


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def _zncc_planes(c, mu_c, var_c, ref, a, b, depths, k, cost, ok, cost_sum, count):  # pragma: no cover - jitted
    h, w = c.shape
    p = k // 2
    S = depths.shape[0]
    g = np.zeros((h, w), dtype=np.float32)
    col = np.zeros((3, w + 2 * p), dtype=np.float64)  # window sums down the columns (zero-padded columns)
    pre = np.zeros((3, w + 2 * p + 1), dtype=np.float64)  # running sums along a row of col (pre[:, 0] = 0)
    inv_n = np.empty((h, w), dtype=np.float64)        # 1 / pixels of the window inside the image
    for r in range(h):
        nr = min(r + p, h - 1) - max(r - p, 0) + 1
        for j in range(w):
            inv_n[r, j] = 1.0 / (nr * (min(j + p, w - 1) - max(j - p, 0) + 1))
    for s in range(S):
        _warp_plane(ref, a, b, depths[s], p, g, ok[s])
        col[:] = 0.0
        for r in range(min(p, h)):
            for j in range(w):
                x = np.float64(g[r, j])
                col[0, j + p] += x
                col[1, j + p] += x * x
                col[2, j + p] += x * c[r, j]
        for r in range(h):
            # rows r - p .. r + p down each column: add the row entering, drop the one leaving
            if r + p < h:
                rr = r + p
                for j in range(w):
                    x = np.float64(g[rr, j])
                    col[0, j + p] += x
                    col[1, j + p] += x * x
                    col[2, j + p] += x * c[rr, j]
            if r - p - 1 >= 0:
                rr = r - p - 1
                for j in range(w):
                    x = np.float64(g[rr, j])
                    col[0, j + p] -= x
                    col[1, j + p] -= x * x
                    col[2, j + p] -= x * c[rr, j]
            # and the k columns around each pixel: differences of running sums along the (zero-padded) row
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            for j in range(w + 2 * p):
                a0 += col[0, j]
                a1 += col[1, j]
                a2 += col[2, j]
                pre[0, j + 1] = a0
                pre[1, j + 1] = a1
                pre[2, j + 1] = a2
            for j in range(w):
                n = inv_n[r, j]
                mu_r = np.float32((pre[0, j + k] - pre[0, j]) * n)
                var_r = max(np.float32((pre[1, j + k] - pre[1, j]) * n) - mu_r * mu_r, np.float32(0.0))
                cov = np.float32((pre[2, j + k] - pre[2, j]) * n) - mu_r * mu_c[r, j]
                z = cov / np.sqrt(var_r * var_c[r, j] + np.float32(1e-8))
                z = min(max(z, np.float32(-1.0)), np.float32(1.0))
                e = (np.float32(1.0) - z) * np.float32(0.5)
                seen = ok[s, r, j]
                cost[s, r, j] = e if seen else np.float32(1.0)
                cost_sum[s, r, j] += e if seen else np.float32(0.0)
                count[s, r, j] += np.float32(1.0) if seen else np.float32(0.0)


def zncc_cost_numba(c: torch.Tensor, mu_c: torch.Tensor, var_c: torch.Tensor, ref_gray: torch.Tensor,
                    a: torch.Tensor, b: torch.Tensor, depths: torch.Tensor, k: int, cost_sum: torch.Tensor,
                    count: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """What ``mvs._zncc_cost`` computes, for fronto-parallel planes: ``c``, ``mu_c``, ``var_c`` [h, w]
    float32 (current luma, its window mean / variance), ``ref_gray`` [rh, rw] float32, ``a`` [3, N]
    and ``b`` [3] float32 (a pixel's point at depth d in the reference: a * d + b), ``depths`` [S]
    float32 (one per plane) -> (cost [S, h, w] float32, seen [S, h, w] bool). CPU tensors. The cost
    where seen is added to ``cost_sum`` and 1 to ``count`` ([S, h, w] float32, contiguous, in place)."""
    h, w = c.shape
    S = int(depths.shape[0])
    cost = torch.empty(S, h, w, dtype=torch.float32)
    ok = torch.empty(S, h, w, dtype=torch.bool)
    arr = lambda t: t.detach().contiguous().to(torch.float32).numpy()  # noqa: E731
    padded = torch.nn.functional.pad(ref_gray.to(torch.float32)[None], (1, 2, 1, 2))[0]  # zeros around: taps outside
    _zncc_planes(arr(c), arr(mu_c), arr(var_c), arr(padded), arr(a), arr(b.reshape(-1)), arr(depths), int(k),
                 cost.numpy(), ok.numpy(), cost_sum.numpy(), count.numpy())
    return cost, ok


def box_numba(x: torch.Tensor, k: int) -> torch.Tensor:
    """What ``mvs._box`` computes for a CPU float32 ``x`` [..., h, w]."""
    shape = x.shape
    flat = x.detach().contiguous().to(torch.float32).reshape(-1, shape[-2], shape[-1])
    out = torch.empty_like(flat)
    _box_planes(flat.numpy(), int(k), out.numpy())
    return out.reshape(shape)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _joint(cost_sum, count, out):  # pragma: no cover - jitted
    S, N = cost_sum.shape
    for s in range(S):
        for i in range(N):
            n = count[s, i]
            out[s, i] = cost_sum[s, i] / n if n > 0 else np.float32(1.0)


def joint_numba(cost_sum: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """[S, h, w]: ``cost_sum / count`` where ``count`` > 0, else 1 (float32, contiguous CPU tensors)."""
    out = torch.empty_like(cost_sum)
    _joint(cost_sum.reshape(cost_sum.shape[0], -1).numpy(), count.reshape(count.shape[0], -1).numpy(),
           out.reshape(out.shape[0], -1).numpy())
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _winner(joint, best, idx, c_lo, c_hi, second):  # pragma: no cover - jitted
    S, N = joint.shape
    for i in range(N):
        best[i] = joint[0, i]
        idx[i] = 0
    for s in range(1, S):
        for i in range(N):
            if joint[s, i] < best[i]:
                best[i] = joint[s, i]
                idx[i] = s
    for i in range(N):
        second[i] = np.float32(1.0)
        c_lo[i] = joint[max(idx[i] - 1, 0), i]
        c_hi[i] = joint[min(idx[i] + 1, S - 1), i]
    for s in range(S):
        for i in range(N):
            if abs(s - idx[i]) > 2 and joint[s, i] < second[i]:
                second[i] = joint[s, i]


def winner_numba(joint: torch.Tensor):
    """What ``mvs._winner`` computes (``joint`` [S, h, w] float32 CPU): (best, idx int64, cost at idx - 1,
    at idx + 1 (clamped to the planes), the least cost more than two planes away (1 where none)), [h, w] each."""
    S, h, w = joint.shape
    best, c_lo, c_hi, second = (torch.empty(h, w, dtype=torch.float32) for _ in range(4))
    idx = torch.empty(h, w, dtype=torch.int64)
    _winner(joint.contiguous().reshape(S, -1).numpy(), best.view(-1).numpy(), idx.view(-1).numpy(),
            c_lo.view(-1).numpy(), c_hi.view(-1).numpy(), second.view(-1).numpy())
    return best, idx, c_lo, c_hi, second


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _agreement(cost, ok, idx, agree, seen):  # pragma: no cover - jitted
    S, N = cost.shape
    low = np.full(N, np.inf, dtype=np.float32)
    near = np.full(N, np.inf, dtype=np.float32)
    for s in range(S):
        for i in range(N):
            x = cost[s, i]
            if x < low[i]:
                low[i] = x
            if abs(s - idx[i]) <= 3 and x < near[i]:
                near[i] = x
    for i in range(N):
        seen[i] = ok[idx[i], i]
        agree[i] = seen[i] and near[i] <= low[i]


def agreement_numba(cost: torch.Tensor, ok: torch.Tensor, idx: torch.Tensor):
    """What ``mvs._agreement`` computes (CPU tensors): (agree, seen) [h, w] bool."""
    S, h, w = cost.shape
    agree = torch.empty(h, w, dtype=torch.bool)
    seen = torch.empty(h, w, dtype=torch.bool)
    _agreement(cost.contiguous().reshape(S, -1).numpy(), ok.contiguous().reshape(S, -1).numpy(),
               idx.contiguous().reshape(-1).numpy(), agree.view(-1).numpy(), seen.view(-1).numpy())
    return agree, seen


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _luma_area(rgb, out):  # pragma: no cover - jitted
    H, W = rgb.shape[0], rgb.shape[1]
    h, w = out.shape
    cr, cg, cb = np.float32(0.299 / 255.0), np.float32(0.587 / 255.0), np.float32(0.114 / 255.0)
    acc = np.zeros(w, dtype=np.float64)
    xs0 = np.empty(w, dtype=np.int64)   # adaptive average pooling's columns: floor, ceil (computed once:
    xs1 = np.empty(w, dtype=np.int64)   # two integer divisions per column and input row cost ~2 ms a frame)
    for j in range(w):
        xs0[j], xs1[j] = (j * W) // w, -((-(j + 1) * W) // w)
    for i in range(h):
        y0, y1 = (i * H) // h, -((-(i + 1) * H) // h)   # adaptive average pooling's rows: floor, ceil
        acc[:] = 0.0
        for y in range(y0, y1):
            for j in range(w):
                t = 0.0
                for x in range(xs0[j], xs1[j]):
                    t += cr * np.float32(rgb[y, x, 0]) + cg * np.float32(rgb[y, x, 1]) + cb * np.float32(rgb[y, x, 2])
                acc[j] += t
        for j in range(w):
            out[i, j] = acc[j] / ((y1 - y0) * (xs1[j] - xs0[j]))


def luma_area_numba(rgb: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Luma (0.299 R + 0.587 G + 0.114 B) / 255 of ``rgb`` ([H, W, 3] uint8 CPU) area-averaged to [h, w]
    float32, as ``F.interpolate(mode="area")`` (adaptive average pooling) of the float luma."""
    out = torch.empty(h, w, dtype=torch.float32)
    _luma_area(rgb.contiguous().numpy(), out.numpy())
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _taps(n_out, n_in):  # pragma: no cover - jitted
    """Bilinear taps of ``F.interpolate(align_corners=False)`` along one axis: (i0, i1, w1) per output."""
    scale = np.float32(n_in / n_out)
    i0 = np.empty(n_out, dtype=np.int64)
    i1 = np.empty(n_out, dtype=np.int64)
    w1 = np.empty(n_out, dtype=np.float32)
    for o in range(n_out):
        src = max(scale * (np.float32(o) + np.float32(0.5)) - np.float32(0.5), np.float32(0.0))
        a = min(int(src), n_in - 1)
        i0[o] = a
        i1[o] = a + 1 if a < n_in - 1 else a
        w1[o] = src - np.float32(a)
    return i0, i1, w1


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _upsample(depth, conf, out_d, out_c):  # pragma: no cover - jitted
    h, w = depth.shape
    H, W = out_d.shape
    y0, y1, wy = _taps(H, h)
    x0, x1, wx = _taps(W, w)
    one = np.float32(1.0)
    for r in range(H):
        a, b, fy = y0[r], y1[r], wy[r]
        for c in range(W):
            p, q, fx = x0[c], x1[c], wx[c]
            w00, w01, w10, w11 = (one - fy) * (one - fx), (one - fy) * fx, fy * (one - fx), fy * fx
            d00, d01, d10, d11 = depth[a, p], depth[a, q], depth[b, p], depth[b, q]
            cover = (w00 * (d00 > 0) + w01 * (d01 > 0)) + (w10 * (d10 > 0) + w11 * (d11 > 0))
            if cover > np.float32(0.999):
                zero = np.float32(0.0)  # (cover > 0.999: every tap with weight has depth)
                inv = ((w00 * (one / d00 if d00 > 0 else zero) + w01 * (one / d01 if d01 > 0 else zero))
                       + (w10 * (one / d10 if d10 > 0 else zero) + w11 * (one / d11 if d11 > 0 else zero)))
                out_d[r, c] = one / max(inv, np.float32(1e-6))
                out_c[r, c] = (w00 * conf[a, p] + w01 * conf[a, q]) + (w10 * conf[b, p] + w11 * conf[b, q])
            else:
                out_d[r, c] = np.float32(0.0)
                out_c[r, c] = np.float32(0.0)


def upsample_numba(depth: torch.Tensor, conf: torch.Tensor, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """What ``mvs.upsample_depth`` computes (CPU float32 [h, w] -> [H, W] each), in one pass."""
    out_d = torch.empty(H, W, dtype=torch.float32)
    out_c = torch.empty(H, W, dtype=torch.float32)
    _upsample(depth.contiguous().to(torch.float32).numpy(), conf.contiguous().to(torch.float32).numpy(),
              out_d.numpy(), out_c.numpy())
    return out_d, out_c
