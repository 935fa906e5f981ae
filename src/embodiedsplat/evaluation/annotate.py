"""Point-cloud annotation from semantic Gaussians (supp. A.1, eq. 10-11, after GaussianFormer).

logit(p) = sum over Gaussians i near p of  opacity_i * exp(-1/2 d^T Sigma_i^-1 d) * P_i,  d = p - mu_i,

where "near" means a Mahalanobis distance below ``cutoff`` (a few sigma). Candidate pairs come from a
uniform spatial grid: every Gaussian is entered in the cells its ``cutoff``-sigma box overlaps and every
point looks up its own cell. Everything is vectorised torch, chunked over points to bound memory.
"""

from __future__ import annotations

import torch

from ..errors import FrameError
from ..geometry import matrix_from_quaternion


def _check(name: str, t: torch.Tensor, shape: tuple) -> None:
    if not isinstance(t, torch.Tensor):
        raise FrameError(name, f"got {type(t).__name__}, expected a torch tensor")
    if t.ndim != len(shape) or any(s is not None and a != s for a, s in zip(t.shape, shape, strict=True)):
        raise FrameError(name, f"got shape {tuple(t.shape)}, expected {shape} (None = any)")


def annotate_points(
    points: torch.Tensor, means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor,
    opacities: torch.Tensor, logits: torch.Tensor, cutoff: float = 3.0, cell: float | None = None,
    max_cells_per_axis: int = 5, chunk_pairs: int = 2_000_000,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mahalanobis-weighted aggregation of per-Gaussian logits at query points.

    Args:
        points: [N, 3] float query points (world).
        means: [M, 3]; quats: [M, 4] (w, x, y, z); scales: [M, 3] linear standard deviations;
        opacities: [M] in [0, 1]; logits: [M, C] per-Gaussian semantic logits / probabilities.
        cutoff: support radius in standard deviations (pairs beyond it contribute nothing).
        cell: grid cell size (m); default the 90th percentile of the Gaussians' support radii.
        max_cells_per_axis: a Gaussian's support is clipped to this many cells per axis (bounds
            the cost of the few very large Gaussians).
        chunk_pairs: candidate (point, Gaussian) pairs processed at once.

    Returns:
        point_logits: [N, C] float32 aggregated logits.
        weight: [N] float32 total Mahalanobis weight per point (0 = no Gaussian reaches it).
    """
    _check("points", points, (None, 3))
    M = means.shape[0] if isinstance(means, torch.Tensor) else -1
    _check("means", means, (None, 3))
    _check("quats", quats, (M, 4))
    _check("scales", scales, (M, 3))
    _check("opacities", opacities, (M,))
    _check("logits", logits, (M, None))
    if not cutoff > 0:
        raise FrameError("cutoff", f"got {cutoff!r}, expected > 0")
    device = means.device
    N, C = points.shape[0], logits.shape[1]
    out = torch.zeros(N, C, dtype=torch.float32, device=device)
    weight = torch.zeros(N, dtype=torch.float32, device=device)
    live = (opacities > 0) & (logits.abs().sum(1) > 0)
    if N == 0 or not bool(live.any()):
        return out, weight
    mu = means[live].float()
    R = matrix_from_quaternion(quats[live].float())                       # [G, 3, 3]
    inv_s = 1.0 / scales[live].float().clamp_min(1e-6)             # [G, 3]
    opa = opacities[live].float()
    P = logits[live].float()
    radius = cutoff * scales[live].float().max(1).values           # [G]
    # axis-aligned half extent of the cutoff ellipsoid: |R| @ (cutoff * s)
    half = (R.abs() @ (cutoff * scales[live].float())[:, :, None])[:, :, 0]
    h = float(cell) if cell is not None else float(torch.quantile(radius[: 200_000], 0.9).clamp_min(1e-3))
    half = torch.minimum(half, torch.full_like(half, h * (max_cells_per_axis - 1) / 2))
    pts = points.to(device).float()
    origin = torch.minimum(pts.min(0).values, (mu - half).min(0).values) - h
    lo = torch.floor((mu - half - origin) / h).long()
    hi = torch.floor((mu + half - origin) / h).long()
    span = hi - lo + 1                                             # [G, 3]
    dims = torch.maximum(hi.max(0).values, torch.floor((pts - origin) / h).long().max(0).values) + 2

    def key(ijk: torch.Tensor) -> torch.Tensor:
        return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]

    # every (Gaussian, overlapped cell) entry
    counts = span.prod(1)
    g_of = torch.repeat_interleave(torch.arange(mu.shape[0], device=device), counts)
    start = torch.cumsum(counts, 0) - counts
    r = torch.arange(g_of.shape[0], device=device) - start[g_of]
    sy, sz = span[g_of, 1], span[g_of, 2]
    off = torch.stack([r // (sy * sz), (r // sz) % sy, r % sz], 1)
    cell_key = key(lo[g_of] + off)
    order = torch.argsort(cell_key)
    cell_key, g_of = cell_key[order], g_of[order]
    # each point's candidates: the entries of its own cell
    p_key = key(torch.floor((pts - origin) / h).long())
    first = torch.searchsorted(cell_key, p_key, side="left")
    n_cand = torch.searchsorted(cell_key, p_key, side="right") - first
    cum = torch.cumsum(n_cand, 0)
    s = 0
    while s < N:
        base = int(cum[s - 1]) if s else 0
        e = int(torch.searchsorted(cum, torch.tensor(base + chunk_pairs, device=device), side="right"))
        e = min(max(e, s + 1), N)
        cnt = n_cand[s:e]
        p_idx = torch.repeat_interleave(torch.arange(s, e, device=device), cnt)
        if p_idx.numel():
            st = torch.repeat_interleave(first[s:e] - (torch.cumsum(cnt, 0) - cnt), cnt)
            g = g_of[st + torch.arange(p_idx.shape[0], device=device)]
            d = pts[p_idx] - mu[g]                                 # [P, 3]
            local = torch.einsum("pji,pj->pi", R[g], d) * inv_s[g]  # R^T d / s
            m2 = (local * local).sum(1)
            ok = m2 <= cutoff * cutoff
            p_idx, g, m2 = p_idx[ok], g[ok], m2[ok]
            w = opa[g] * torch.exp(-0.5 * m2)
            out.index_add_(0, p_idx, w[:, None] * P[g])
            weight.index_add_(0, p_idx, w)
        s = e
    return out, weight


def annotate_labels(point_logits: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """[N] int64 argmax class per point, -1 where no Gaussian reaches the point."""
    labels = point_logits.argmax(1)
    return torch.where((weight > 0) & (point_logits.sum(1) > 0), labels, torch.full_like(labels, -1))
