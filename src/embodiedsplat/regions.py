"""Superpoints of the map: a region graph over Gaussian centres, and label smoothing over its regions.

Per-Gaussian semantics are speckled (each Gaussian fused a few noisy views); a surface that is one
piece of geometry should carry one label. :func:`superpoints` cuts the map into regions that are
each a smooth, similarly coloured piece of surface:

1. Gaussians are binned into cubic voxels of side ``voxel``. Per voxel: the centroid, the mean colour
   and the dominant surface normal (principal eigenvector of the mean of ``n n^T``, so the arbitrary
   sign of a Gaussian's normal does not matter) with its coherence (that eigenvalue, 1/3 .. 1).
2. A Gaussian belongs to its voxel's node only if its own normal agrees with the voxel's normal
   (``|n_i . n_v| >= cos(normal_deg)``), its colour is within ``color_max`` of the voxel's and it lies
   within ``offset_max * voxel`` of the voxel's tangent plane; a voxel whose normals disagree (an
   edge or a corner: coherence < ``coherence_min``) forms no node.
   Gaussians left out stay regions of their own, so they are never smoothed with anything.
3. Two face-, edge- or corner-adjacent nodes are joined when their normals agree, their colours are
   within ``color_max`` and each centroid lies within ``offset_max * voxel`` of the other's tangent
   plane (so a step, e.g. a drawer front before its cabinet, or a thin object on a table, cuts).
4. Regions are the connected components of that graph (min-label propagation with pointer jumping,
   torch only, on any device).

A clear geometric boundary (a crease of more than ``normal_deg``, a step of more than
``offset_max * voxel``, a gap of a whole voxel) is never crossed. :func:`smooth_over_regions` then
replaces each Gaussian's row (class probabilities or query scores) by the weighted mean of its
region. Used by :meth:`OnlineMapper.classify` / :meth:`OnlineMapper.query` when ``smooth=True`` or
``MapConfig.smoothing == "superpoints"``.
"""

from __future__ import annotations

import math

import torch

from .geometry import matrix_from_quaternion

# the 13 "forward" neighbour offsets of the 26-neighbourhood (each undirected voxel pair once)
_OFFSETS = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)]


def gaussian_normals(scales: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
    """Unit normals [M, 3] (sign arbitrary): the axis of each Gaussian's smallest scale.

    scales [M, 3] float std-devs, quats [M, 4] wxyz. The map's Gaussians are surface discs (their
    thinnest axis is the depth normal), so this is the surface normal.
    """
    R = matrix_from_quaternion(quats.float())  # [M, 3, 3], columns = local axes
    k = scales.float().argmin(1)  # [M]
    return torch.gather(R, 2, k[:, None, None].expand(-1, 3, 1))[..., 0]


def connected_components(num_nodes: int, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Component label [num_nodes] int64 (the smallest node id of the component) of an undirected
    graph given by edges ``a`` [E], ``b`` [E] int64. Min-label hooking with pointer jumping."""
    labels = torch.arange(num_nodes, device=a.device)
    if a.numel() == 0:
        return labels
    while True:
        la, lb = labels[a], labels[b]
        m = torch.minimum(la, lb)
        new = labels.clone()
        # hook both the endpoints and their current roots onto the smaller label
        for tgt in (a, b, la, lb):
            new.scatter_reduce_(0, tgt, m, reduce="amin")
        while True:  # pointer jumping: every node points at its root
            nxt = new[new]
            if torch.equal(nxt, new):
                break
            new = nxt
        if torch.equal(new, labels):
            return labels
        labels = new


def superpoints(
    means: torch.Tensor,
    normals: torch.Tensor,
    colors: torch.Tensor,
    *,
    voxel: float = 0.05,
    normal_deg: float = 25.0,
    color_max: float = 0.1,
    offset_max: float = 0.25,
    coherence_min: float = 0.85,
) -> torch.Tensor:
    """Region id [M] int64 per Gaussian (ids 0 .. R-1, dense; see the module docstring).

    Args:
        means: [M, 3] float Gaussian centres (metres).
        normals: [M, 3] float unit normals, sign arbitrary (:func:`gaussian_normals`).
        colors: [M, 3] float RGB in [0, 1].
        voxel: voxel side (metres) of the graph's nodes, > 0.
        normal_deg: largest angle (degrees) between the normals of joined Gaussians / nodes, in (0, 90).
        color_max: largest Euclidean RGB distance of joined Gaussians / nodes, > 0.
        offset_max: largest distance of a node's centroid from its neighbour's tangent plane, in voxels.
        coherence_min: smallest normal coherence (1/3 .. 1) of a voxel that forms a node.
    """
    M = int(means.shape[0])
    if means.ndim != 2 or means.shape[1] != 3 or tuple(normals.shape) != (M, 3) or tuple(colors.shape) != (M, 3):
        raise ValueError(f"means / normals / colors must be [M, 3], got {tuple(means.shape)}, "
                         f"{tuple(normals.shape)}, {tuple(colors.shape)}")
    if not (voxel > 0 and 0 < normal_deg < 90 and color_max > 0 and offset_max > 0 and 1 / 3 <= coherence_min <= 1):
        raise ValueError("superpoints: voxel > 0, 0 < normal_deg < 90, color_max > 0, offset_max > 0 and "
                         "1/3 <= coherence_min <= 1 expected")
    dev = means.device
    if M == 0:
        return torch.zeros(0, dtype=torch.int64, device=dev)
    p = means.double()
    n = normals.double()
    n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)
    c = colors.double()
    cos_min = math.cos(math.radians(normal_deg))

    cell = torch.floor((p - p.min(0).values) / voxel).long()  # [M, 3] >= 0
    dims = cell.max(0).values + 3  # room for the +1 neighbour offsets
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    ukey, vox = torch.unique(key, return_inverse=True)  # ukey sorted; vox [M] in 0..V-1
    V = int(ukey.numel())
    count = torch.zeros(V, dtype=torch.float64, device=dev).index_add_(0, vox, torch.ones(M, dtype=torch.float64, device=dev))

    def vmean(x: torch.Tensor) -> torch.Tensor:  # [M, k] -> [V, k]
        return torch.zeros((V,) + x.shape[1:], dtype=x.dtype, device=dev).index_add_(0, vox, x) / count.view(-1, *[1] * (x.ndim - 1))

    T = vmean((n[:, :, None] * n[:, None, :]))  # [V, 3, 3] structure tensor of the normals
    evals, evecs = torch.linalg.eigh(T)
    vnorm, coherence = evecs[..., 2], evals[:, 2]  # dominant normal and its share
    vcol = vmean(c)
    # members: Gaussians that agree with their voxel; a voxel without a coherent normal has none
    member = ((n * vnorm[vox]).sum(1).abs() >= cos_min) & ((c - vcol[vox]).norm(dim=1) <= color_max) \
        & (coherence[vox] >= coherence_min)

    def node_means(member):  # centroid, colour over members; has a member
        mcount = torch.zeros(V, dtype=torch.float64, device=dev).index_add_(0, vox, member.double())
        safe = mcount.clamp_min(1)[:, None]
        w = member.double()[:, None]
        cen = torch.zeros(V, 3, dtype=torch.float64, device=dev).index_add_(0, vox, p * w) / safe
        col = torch.zeros(V, 3, dtype=torch.float64, device=dev).index_add_(0, vox, c * w) / safe
        return cen, col, mcount > 0

    # a step inside one voxel (a drawer front proud of its cabinet): members must also lie on the
    # node's tangent plane, so the minority surface leaves the node (and its own voxels cut by offset)
    # (a few rounds: each moves the centroid towards the majority surface)
    on_normal = member
    for _ in range(3):
        cen, _, _ = node_means(member)
        member = on_normal & (((p - cen[vox]) * vnorm[vox]).sum(1).abs() <= offset_max * voxel)
    cen, col, has = node_means(member)

    # edges between adjacent nodes
    vc = torch.stack([ukey // (dims[1] * dims[2]), (ukey // dims[2]) % dims[1], ukey % dims[2]], 1)  # [V, 3]
    ea, eb = [], []
    for off in _OFFSETS:
        nk = vc + torch.tensor(off, device=dev)
        ok = (nk >= 0).all(1)
        nkey = (nk[:, 0] * dims[1] + nk[:, 1]) * dims[2] + nk[:, 2]
        pos = torch.searchsorted(ukey, nkey).clamp_max(V - 1)
        hit = ok & (ukey[pos] == nkey)
        src = torch.nonzero(hit)[:, 0]
        ea.append(src)
        eb.append(pos[src])
    a, b = torch.cat(ea), torch.cat(eb)
    d = cen[b] - cen[a]
    keep = has[a] & has[b] \
        & ((vnorm[a] * vnorm[b]).sum(1).abs() >= cos_min) \
        & ((col[a] - col[b]).norm(dim=1) <= color_max) \
        & ((vnorm[a] * d).sum(1).abs() <= offset_max * voxel) \
        & ((vnorm[b] * d).sum(1).abs() <= offset_max * voxel)
    comp = connected_components(V, a[keep], b[keep])  # [V]

    # Gaussians outside every node are singletons: ids V + their index, never shared
    region = torch.where(member, comp[vox], V + torch.arange(M, device=dev))
    return torch.unique(region, return_inverse=True)[1]


def smooth_over_regions(values: torch.Tensor, regions: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Each row replaced by the weighted mean of its region's rows.

    values [M, C] (or [M]) float, regions [M] int64 region ids (>= 0), weights [M] float >= 0 (None:
    uniform). A region whose weights sum to 0 keeps its rows. Returns float32 of ``values``' shape.
    """
    single = values.ndim == 1
    v = values[:, None] if single else values
    M = v.shape[0]
    if tuple(regions.shape) != (M,):
        raise ValueError(f"regions must be [M] = [{M}], got {tuple(regions.shape)}")
    if M == 0:
        return values.float()
    w = torch.ones(M, dtype=torch.float64, device=v.device) if weights is None else weights.double().clamp_min(0)
    R = int(regions.max()) + 1
    tot = torch.zeros(R, dtype=torch.float64, device=v.device).index_add_(0, regions, w)[regions]  # [M]
    acc = torch.zeros(R, v.shape[1], dtype=torch.float64, device=v.device).index_add_(
        0, regions, v.double() * w[:, None])[regions]  # [M, C]
    ok = tot > 0
    out = torch.where(ok[:, None], acc / tot.clamp_min(1e-300)[:, None], v.double()).float()
    return out[:, 0] if single else out
