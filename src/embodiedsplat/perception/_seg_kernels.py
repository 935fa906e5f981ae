"""numba kernels of the segmenter's and the structure prior's per-pixel passes (CPU, output-identical).

Each kernel does in one loop what a numpy reference does with many full-image or [n, F] temporaries:
``GeometricSegmenter._points_normals_numpy`` / ``_edges_numpy`` (float32), ``StructurePrior.
_points_normals_numpy``, the bincount plane fits (``structure._fit_numpy``) and the split's tests
(``structure.split_masks_numpy``) (float64). The same operations in the same order (sums of three left
to right, as numpy reduces a length-3 axis; ``np.cross``'s a1 b2 - a2 b1; per-segment sums in point
order, as ``np.bincount``; no fused multiply-add: ``fastmath=False``), so the outputs are bit-identical
(tests/test_perception_speed.py checks them on random inputs and kitchen frames). What numpy would round
differently stays numpy's: the float32 crease cosines (``np.cos`` may differ from libm by an ulp), the
matrix products and ``eigh``. Compiled at first use and cached (``cache=True``, as :mod:`..kernels`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_TINY = np.float32(1e-12)


@njit(fastmath=False, cache=True, nogil=True)
def points_normals(zs, u, v, k):  # pragma: no cover - compiled
    """zs [h, w] float32 smoothed depth, u [w], v [h] float32 ray slopes, k >= 1 step ->
    P [h, w, 3] float32 camera points, n [h, w, 3] float32 unit normals facing the camera,
    n_ok [h, w] bool (the normal's length > 1e-12)."""
    h, w = zs.shape
    P = np.empty((h, w, 3), np.float32)
    for r in range(h):
        for c in range(w):
            z = zs[r, c]
            P[r, c, 0] = z * u[c]
            P[r, c, 1] = z * v[r]
            P[r, c, 2] = z
    n = np.empty((h, w, 3), np.float32)
    n_ok = np.empty((h, w), np.bool_)
    zero = np.float32(0.0)
    for r in range(h):
        ry = r >= k and r < h - k
        for c in range(w):
            if c >= k and c < w - k:
                a0 = P[r, c + k, 0] - P[r, c - k, 0]
                a1 = P[r, c + k, 1] - P[r, c - k, 1]
                a2 = P[r, c + k, 2] - P[r, c - k, 2]
            else:
                a0 = zero
                a1 = zero
                a2 = zero
            if ry:
                b0 = P[r + k, c, 0] - P[r - k, c, 0]
                b1 = P[r + k, c, 1] - P[r - k, c, 1]
                b2 = P[r + k, c, 2] - P[r - k, c, 2]
            else:
                b0 = zero
                b1 = zero
                b2 = zero
            c0 = a1 * b2 - a2 * b1
            c1 = a2 * b0 - a0 * b2
            c2 = a0 * b1 - a1 * b0
            norm = np.sqrt((c0 * c0 + c1 * c1) + c2 * c2)
            d = max(norm, _TINY)
            c0 = c0 / d
            c1 = c1 / d
            c2 = c2 / d
            if (c0 * P[r, c, 0] + c1 * P[r, c, 1]) + c2 * P[r, c, 2] > zero:
                c0 = -c0
                c1 = -c1
                c2 = -c2
            n[r, c, 0] = c0
            n[r, c, 1] = c1
            n[r, c, 2] = c2
            n_ok[r, c] = norm > _TINY
    return P, n, n_ok


@njit(fastmath=False, cache=True, nogil=True)
def edges(z, valid, P, n, n_ok, cos_cc, cos_cx, jump, k):  # pragma: no cover - compiled
    """[h, w] bool: no usable normal, a depth jump to a 4-neighbour (``|a - b| > jump * min(a, b)``),
    a crease to the pixel ``k`` right / down (concave: cos < cos_cc, convex: cos < cos_cx, thresholds
    [h, w] float32 of the first pixel of the pair), or no depth."""
    h, w = z.shape
    edge = np.empty((h, w), np.bool_)
    for r in range(h):
        for c in range(w):
            edge[r, c] = (not n_ok[r, c]) or (not valid[r, c])
    zero = np.float32(0.0)
    for r in range(h):
        for c in range(w):
            a = z[r, c]
            if c + 1 < w:
                b = z[r, c + 1]
                if abs(a - b) > jump * min(a, b):
                    edge[r, c] = True
                    edge[r, c + 1] = True
            if r + 1 < h:
                b = z[r + 1, c]
                if abs(a - b) > jump * min(a, b):
                    edge[r, c] = True
                    edge[r + 1, c] = True
            for dr, dc in ((0, k), (k, 0)):
                r2 = r + dr
                c2 = c + dc
                if r2 >= h or c2 >= w:
                    continue
                p0 = n[r, c, 0]
                p1 = n[r, c, 1]
                p2 = n[r, c, 2]
                q0 = n[r2, c2, 0]
                q1 = n[r2, c2, 1]
                q2 = n[r2, c2, 2]
                cos = (p0 * q0 + p1 * q1) + p2 * q2
                convex = (((p0 - q0) * (P[r, c, 0] - P[r2, c2, 0]) + (p1 - q1) * (P[r, c, 1] - P[r2, c2, 1]))
                          + (p2 - q2) * (P[r, c, 2] - P[r2, c2, 2])) > zero
                if convex:
                    crease = cos < cos_cx[r, c]
                else:
                    crease = cos < cos_cc[r, c]
                if crease:
                    edge[r, c] = True
                    edge[r2, c2] = True
    return edge


@njit(fastmath=False, cache=True, nogil=True, error_model="numpy")
def split_masks(h, behind, lat, off_cam, top, lo, hi, hc, band_lo, band_hi, worktop_depth, sink_lo,
                sink_hi):  # pragma: no cover - compiled
    """The per-pixel tests of ``StructurePrior.split`` (float64, as its numpy reference
    ``split_masks_numpy``): h [n] heights, behind / lat [n, F] (behind each front's plane, along its
    side), off_cam [F] the camera's "behind" of each front, top / lo / hi [F] the fronts' top heights and
    lateral extents, hc the camera's height. Returns worktop [n], sink [n] bool (sink already without
    worktop and front pixels)."""
    n, F = behind.shape
    worktop = np.zeros(n, np.bool_)
    sink = np.zeros(n, np.bool_)
    for i in range(n):
        wt = False
        sk = False
        fr = False
        for f in range(F):
            b = behind[i, f]
            la = lat[i, f]
            dh = h[i] - top[f]
            if (la >= lo[f] - 0.05 and la <= hi[f] + 0.05 and b >= -0.05 and b <= worktop_depth
                    and dh >= band_lo and dh <= band_hi):
                wt = True
            ins = la >= lo[f] and la <= hi[f]
            if ins and abs(b) < 0.05 and dh < 0.05:
                fr = True
            if not sk and ins and b >= 0.1 and b <= worktop_depth - 0.05 and dh <= -sink_lo and dh >= -sink_hi \
                    and hc > top[f]:
                t = (top[f] - hc) / (h[i] - hc)
                if off_cam[f] + t * (b - off_cam[f]) >= 0.05:
                    sk = True
        worktop[i] = wt
        sink[i] = sk and not fr and not wt
    return worktop, sink


@njit(fastmath=False, cache=True, nogil=True)
def plane_moments(seg, w, pts, M):  # pragma: no cover - compiled
    """Weighted per-segment moments, as ``np.bincount`` sums them (in point order, float64): seg [N]
    int64 segment of each point, w [N] weights, pts [N, 3] -> count [M], mean [M, 3] (sum / max(count, 1)),
    covariance [M, 3, 3] (sum of w d_i d_j / max(count - 1, 1); the identity below 3 points)."""
    N = seg.shape[0]
    cnt = np.zeros(M)
    mu = np.zeros((M, 3))
    for i in range(N):
        m = seg[i]
        cnt[m] += w[i]
        for c in range(3):
            mu[m, c] += w[i] * pts[i, c]
    for m in range(M):
        d = max(cnt[m], 1.0)
        for c in range(3):
            mu[m, c] /= d
    cov = np.zeros((M, 3, 3))
    for n in range(N):
        m = seg[n]
        d0 = pts[n, 0] - mu[m, 0]
        d1 = pts[n, 1] - mu[m, 1]
        d2 = pts[n, 2] - mu[m, 2]
        wn = w[n]
        cov[m, 0, 0] += wn * d0 * d0
        cov[m, 0, 1] += wn * d0 * d1
        cov[m, 0, 2] += wn * d0 * d2
        cov[m, 1, 1] += wn * d1 * d1
        cov[m, 1, 2] += wn * d1 * d2
        cov[m, 2, 2] += wn * d2 * d2
    for m in range(M):
        d = max(cnt[m] - 1.0, 1.0)
        for i in range(3):
            for j in range(i, 3):
                v = cov[m, i, j] / d
                cov[m, i, j] = v
                cov[m, j, i] = v
        if cnt[m] < 3:
            for i in range(3):
                for j in range(3):
                    cov[m, i, j] = 1.0 if i == j else 0.0
    return cnt, mu, cov


@njit(fastmath=False, cache=True, nogil=True)
def plane_inliers(seg, pts, mu, evec, tol):  # pragma: no cover - compiled
    """[N] bool: |(p - mu[seg]) . evec[seg, :, 0]| < tol (the point is within ``tol`` [N] of its plane)."""
    N = seg.shape[0]
    out = np.empty(N, np.bool_)
    for n in range(N):
        m = seg[n]
        s = ((pts[n, 0] - mu[m, 0]) * evec[m, 0, 0] + (pts[n, 1] - mu[m, 1]) * evec[m, 1, 0]) \
            + (pts[n, 2] - mu[m, 2]) * evec[m, 2, 0]
        out[n] = abs(s) < tol[n]
    return out


@njit(fastmath=False, cache=True, nogil=True)
def prior_points_normals(z, valid, u, v):  # pragma: no cover - compiled
    """The structure prior's camera-frame pass (float64, as ``StructurePrior._points_normals_numpy``):
    z [h, w] depth (0 where not ``valid``), u [w] / v [h] ray slopes -> points P [h, w, 3], unit normals
    n [h, w, 3] facing the camera (central differences one pixel apart), ok [h, w] bool: the pixel and its
    four neighbours valid, not on a depth step (second difference of inverse depth < 0.05 of it), not on
    the border, a normal of length > 1e-12."""
    h, w = z.shape
    P = np.empty((h, w, 3))
    iz = np.empty((h, w))
    for r in range(h):
        for c in range(w):
            zz = z[r, c]
            P[r, c, 0] = zz * u[c]
            P[r, c, 1] = zz * v[r]
            P[r, c, 2] = zz
            iz[r, c] = 1.0 / max(zz, 1e-6) if valid[r, c] else 0.0
    n = np.empty((h, w, 3))
    ok = np.empty((h, w), np.bool_)
    for r in range(h):
        ry = r >= 1 and r < h - 1
        for c in range(w):
            rx = c >= 1 and c < w - 1
            if rx:
                a0 = P[r, c + 1, 0] - P[r, c - 1, 0]
                a1 = P[r, c + 1, 1] - P[r, c - 1, 1]
                a2 = P[r, c + 1, 2] - P[r, c - 1, 2]
                d2 = abs((iz[r, c + 1] - 2 * iz[r, c]) + iz[r, c - 1])
            else:
                a0 = a1 = a2 = 0.0
                d2 = 0.0
            if ry:
                b0 = P[r + 1, c, 0] - P[r - 1, c, 0]
                b1 = P[r + 1, c, 1] - P[r - 1, c, 1]
                b2 = P[r + 1, c, 2] - P[r - 1, c, 2]
                d2 = max(d2, abs((iz[r + 1, c] - 2 * iz[r, c]) + iz[r - 1, c]))
            else:
                b0 = b1 = b2 = 0.0
            good = (rx and ry and valid[r, c] and valid[r, c + 1] and valid[r, c - 1] and valid[r + 1, c]
                    and valid[r - 1, c])
            good = good and d2 < 0.05 * iz[r, c]
            c0 = a1 * b2 - a2 * b1
            c1 = a2 * b0 - a0 * b2
            c2 = a0 * b1 - a1 * b0
            norm = np.sqrt((c0 * c0 + c1 * c1) + c2 * c2)
            ok[r, c] = good and norm > 1e-12
            d = max(norm, 1e-12)
            c0 = c0 / d
            c1 = c1 / d
            c2 = c2 / d
            if (c0 * P[r, c, 0] + c1 * P[r, c, 1]) + c2 * P[r, c, 2] > 0:
                c0 = -c0
                c1 = -c1
                c2 = -c2
            n[r, c, 0] = c0
            n[r, c, 1] = c1
            n[r, c, 2] = c2
    return P, n, ok
