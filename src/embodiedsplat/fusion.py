"""Pairing of local with global Gaussians (broader fusion) and the confidence-weighted fusion of the
geometry (eq. 2a / 2b).

Two stages with a backend each (``backend="auto"|"numba"|"torch"``, see :mod:`embodiedsplat.backends`):

* :func:`zbuffer` (used by :func:`pair_with_map`): project the map's centres into the frame's
  strided grid and keep the nearest per cell. Torch reference: :func:`project_to_grid` +
  :func:`nearest_per_cell`; numba: ``_fusion_numba.zbuffer_numba``. **Tie rule** (both backends):
  among Gaussians at exactly the same minimum depth of a cell, the one with the largest id owns it.
* :func:`fuse_pairs`: eq. 2a for centres, colours, scales, opacities and quaternions, eq. 2b for the
  confidence, in place. Torch reference: :func:`fuse_pairs_torch`; numba: ``_fusion_numba``.

The two backends agree up to float32 rounding; where two depths are within rounding of each other
the owner of a cell may differ, so maps are compared order-independently (tests/test_fusion.py).
"""

from __future__ import annotations

import numpy as np
import torch

from . import _fusion_numba
from .backends import resolve_backend
from .config import MapConfig
from .frame import Intrinsics
from .geometry import world_to_camera

_GEOMETRY = ("means", "colors", "scales", "quats", "opacities", "confidence")
"""Per-Gaussian geometry fields that :func:`fuse_pairs` updates (all float32)."""


def project_to_grid(
    means: torch.Tensor, cam_to_world: torch.Tensor, intrinsics: Intrinsics, grid: tuple[int, int], stride: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project world centres [M, 3] into the frame's strided pixel grid (h, w).

    Returns (gidx [V] int64 ids of the Gaussians in front of the camera that land on the grid,
    cell [V] int64 grid cell of each, z [V] float32 camera depth of each).
    """
    h, w = grid
    cam = world_to_camera(means, cam_to_world)
    z = cam[:, 2]
    zs = z.clamp_min(1e-6)
    u = intrinsics.fx * cam[:, 0] / zs + intrinsics.cx
    v = intrinsics.fy * cam[:, 1] / zs + intrinsics.cy
    off = stride // 2
    col = torch.round((u - off) / stride)
    row = torch.round((v - off) / stride)
    ok = (z > 1e-6) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    gidx = torch.nonzero(ok).squeeze(1)
    cell = (row[gidx] * w + col[gidx]).long()
    return gidx, cell, z[gidx]


def nearest_per_cell(gidx: torch.Tensor, cell: torch.Tensor, z: torch.Tensor, num_cells: int):
    """Z-buffer by scatter-reduce: per cell the minimum depth and the id of the Gaussian holding it.

    Args:
        gidx: [V] int64 Gaussian ids; cell: [V] int64 their cells; z: [V] float their depths.
    Returns (zmin [num_cells] float32, +inf where empty; owner [num_cells] int64, -1 where empty).
    Tie rule: among the Gaussians at the minimum depth of a cell the largest id wins (deterministic,
    independent of the order of ``gidx``; the numba z-buffer applies the same rule).
    """
    zmin = torch.full((num_cells,), float("inf"), dtype=z.dtype, device=z.device)
    zmin.scatter_reduce_(0, cell, z, reduce="amin", include_self=True)
    owner = torch.full((num_cells,), -1, dtype=torch.int64, device=z.device)
    at_min = z == zmin[cell]
    owner.scatter_reduce_(0, cell[at_min], gidx[at_min], reduce="amax", include_self=True)
    return zmin, owner


def broader_fusion_pairs(
    local_depth: torch.Tensor, local_cell: torch.Tensor, zmin: torch.Tensor, owner: torch.Tensor, config: MapConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """The broader-fusion rule of FreeSplat++ (supp. A.2).

    Local i at cell c pairs with the nearest global m = owner[c] when
    ``-delta < d_l(i) - zmin[c] < upper`` with ``delta = max(ratio d_l, delta_min)`` and
    ``upper = max(ratio d_l, occluded_max)``; otherwise it is appended.

    Args:
        local_depth: [N] float32 d_l; local_cell: [N] int64 cells.
    Returns:
        (local_ids [P] int64, global_ids [P] int64) of the pairs.
    """
    m = owner[local_cell]
    diff = local_depth - zmin[local_cell]
    delta = torch.clamp_min(config.fuse_delta_ratio * local_depth, config.fuse_delta_min)
    upper = torch.clamp_min(config.fuse_occluded_ratio * local_depth, config.fuse_occluded_max)
    ok = (m >= 0) & (diff > -delta) & (diff < upper)
    local_ids = torch.nonzero(ok).squeeze(1)
    return local_ids, m[local_ids]


def weighted_mean(local: torch.Tensor, glob: torch.Tensor, wl: torch.Tensor, wg: torch.Tensor) -> torch.Tensor:
    """Eq. 2a for any attribute: (wl * local + wg * glob) / (wl + wg); local/glob [P, ...], w [P]."""
    shape = (-1,) + (1,) * (local.ndim - 1)
    wl, wg = wl.reshape(shape), wg.reshape(shape)
    return (wl * local + wg * glob) / (wl + wg)


def fuse_quaternions(ql: torch.Tensor, qg: torch.Tensor, wl: torch.Tensor, wg: torch.Tensor) -> torch.Tensor:
    """Confidence-weighted mean of unit quaternions [P, 4] (sign-aligned, renormalised)."""
    sign = torch.where((ql * qg).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    q = weighted_mean(ql * sign, qg, wl, wg)
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def zbuffer(
    means: torch.Tensor,  # [M, 3] float32 world centres
    cam_to_world: torch.Tensor,  # [4, 4]
    intrinsics: Intrinsics,
    grid: tuple[int, int],
    stride: int,
    backend: str = "auto",
    bounds: BlockBounds | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest map Gaussian per cell of the strided grid (h, w).

    Returns (zmin [h*w] float32 camera depth, +inf where no Gaussian lands; owner [h*w] int64 id of
    the Gaussian, -1 where none). Ties: the largest id (see the module doc). ``backend``: "auto"
    (numba for CPU float32 means), "numba" or "torch". ``bounds``: the :class:`BlockBounds` of
    ``means`` (numba only: blocks outside the frustum are skipped, with the same result).
    """
    which = resolve_backend(backend, means.device, means.dtype == torch.float32)
    if which == "numba":
        boxes = None if bounds is None else bounds.sync(means)
        return _fusion_numba.zbuffer_numba(means, cam_to_world, intrinsics, grid, stride, boxes)
    h, w = grid
    gidx, cell, z = project_to_grid(means, cam_to_world, intrinsics, grid, stride)
    return nearest_per_cell(gidx, cell, z.to(torch.float32), h * w)


class BlockBounds:
    """Axis-aligned boxes of a map's centres per block of ``CULL_BLOCK`` consecutive rows, which let the
    numba :func:`zbuffer` skip the blocks outside a frame's frustum (the mapper appends a keyframe's new
    Gaussians in Morton order of their cells, so a block is a small patch of the scene).

    Kept conservative lazily: the map's store tells it of every in-place write (``GaussianStore.watch``,
    from ``will_write``); :meth:`sync` widens the boxes of the rows written since to hold their new
    centres (a box then holds the old and the new place: it may grow, never miss a row) and computes
    the boxes of the rows appended since. A skipped block has no row on the grid, so the z-buffer is
    the same, bit for bit.
    """

    def __init__(self):
        self.rows = 0                                  # rows [0, rows) lie in their blocks' boxes
        self.boxes = np.zeros((0, 6), np.float32)      # [blocks, 6] min xyz, max xyz
        self.pending: list[torch.Tensor] = []          # rows written in place since the last sync

    def rows_written(self, rows: torch.Tensor | None) -> None:
        """``rows`` [k] int64 of the map are about to change in place (None: any row)."""
        if rows is None:
            self.rows, self.pending = 0, []
        elif self.rows and rows.numel():   # (a map never synced, e.g. on CUDA, keeps nothing)
            self.pending.append(rows.cpu())

    def sync(self, means: torch.Tensor) -> np.ndarray:
        """The boxes [>= blocks, 6] of ``means`` [M, 3] (CPU float32: the map's centres), brought up to date."""
        M = int(means.shape[0])
        if M < self.rows:   # fewer rows than last time: not the same map any more
            self.rows, self.pending = 0, []
        blocks = (M + _fusion_numba.CULL_BLOCK - 1) >> _fusion_numba.CULL_SHIFT
        if blocks > self.boxes.shape[0]:
            boxes = np.zeros((max(blocks, int(self.boxes.shape[0] * 1.5) + 64), 6), np.float32)
            boxes[: self.boxes.shape[0]] = self.boxes
            self.boxes = boxes
        for rows in self.pending:
            _fusion_numba.grow_boxes(means, rows, self.rows, self.boxes)
        self.pending = []
        _fusion_numba.refresh_boxes(means, self.rows >> _fusion_numba.CULL_SHIFT, self.boxes)
        self.rows = M
        return self.boxes


def pair_with_map(
    means: torch.Tensor,  # [M, 3] float32 the map's centres
    cam_to_world: torch.Tensor,  # [4, 4] the frame's pose
    intrinsics: Intrinsics,
    local,  # LocalGaussians of the frame
    config: MapConfig,
    backend: str = "auto",
    bounds: BlockBounds | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs (local_ids [P] int64, global_ids [P] int64) of broader fusion: :func:`zbuffer` of the map
    in the frame's grid, then :func:`broader_fusion_pairs`. Every global id occurs at most once.
    ``bounds``: the map's :class:`BlockBounds` (kept by its store's writes), for the numba z-buffer's
    frustum cull (the same pairs; the torch backend ignores it).

    The order of the pairs is not part of the result (each pair fuses on its own): the torch backend
    orders them by local id, the numba backend by global id, so that the fusion walks the map's rows
    (tens of MB, far beyond the cache) in ascending order instead of at random."""
    if means.shape[0] == 0 or len(local) == 0:
        return pairs_from_zbuffer(means, local, None, config, backend)
    zb = zbuffer(means, cam_to_world, intrinsics, local.grid, config.stride, backend, bounds)
    return pairs_from_zbuffer(means, local, zb, config, backend)


def pairs_from_zbuffer(
    means: torch.Tensor,  # [M, 3] float32 the map's centres (those the z-buffer was built from)
    local,  # LocalGaussians of the frame
    zb: tuple[torch.Tensor, torch.Tensor] | None,  # (zmin, owner) of :func:`zbuffer` in the frame's grid
    config: MapConfig,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """The second half of :func:`pair_with_map`: the pairs of broader fusion from the map's z-buffer
    ``zb`` (None, or an empty map or frame: no pairs). Split off so that a caller may build the
    z-buffer while the frame's local Gaussians are made (``OnlineMapper`` does, on a second thread)."""
    empty = torch.zeros(0, dtype=torch.int64, device=means.device)
    if zb is None or means.shape[0] == 0 or len(local) == 0:
        return empty, empty
    zmin, owner = zb
    fits = local.depth.dtype == torch.float32 and local.depth.device.type == "cpu"
    if resolve_backend(backend, means.device, fits and means.dtype == torch.float32) == "numba":
        return _fusion_numba.broader_pairs_numba(local.depth, local.cell, zmin, owner, config, means.shape[0])
    return broader_fusion_pairs(local.depth, local.cell, zmin.to(means.device), owner.to(means.device), config)


def fuse_pairs_torch(glob, local, li: torch.Tensor, gi: torch.Tensor) -> None:
    """The torch reference of :func:`fuse_pairs` (any device)."""
    wl, wg = local.confidence[li], glob["confidence"][gi]
    # eq. 2a for the centres and the decoded attributes, in one pass over a packed [P, 10] block
    names = ("means", "colors", "scales", "opacities")
    lo = torch.cat([local.means[li], local.colors[li], local.scales[li], local.opacities[li, None]], 1)
    go = torch.cat([glob["means"][gi], glob["colors"][gi], glob["scales"][gi], glob["opacities"][gi, None]], 1)
    fused = weighted_mean(lo, go, wl, wg)
    for name, part in zip(names, fused.split([3, 3, 3, 1], dim=1), strict=True):
        glob[name][gi] = part.squeeze(1) if name == "opacities" else part
    glob["quats"][gi] = fuse_quaternions(local.quats[li], glob["quats"][gi], wl, wg)
    glob["confidence"][gi] = wl + wg  # eq. 2b


def fuse_pairs(glob, local, li: torch.Tensor, gi: torch.Tensor, backend: str = "auto") -> None:
    """Fuse local Gaussians into their paired map Gaussians, in place (eq. 2a, 2b).

    Args:
        glob: the map's geometry: ``glob[name]`` is the writable live-row tensor of each of
            ``means`` [M, 3], ``colors`` [M, 3], ``scales`` [M, 3], ``quats`` [M, 4] (wxyz, unit),
            ``opacities`` [M] and ``confidence`` [M] (a :class:`~embodiedsplat.gaussians.GaussianStore`).
        local: the frame's :class:`~embodiedsplat.gaussians.LocalGaussians` (same device).
        li: [P] int64 local ids; gi: [P] int64 global ids, each at most once (as :func:`pair_with_map`).
        backend: "auto" (numba for contiguous CPU float32 tensors), "numba" or "torch".

    Semantic caches are not touched: a field that needs the confidences before this fusion (Algorithm 1)
    reads them first.
    """
    if li.numel() == 0:
        return
    tensors = [glob[n] for n in _GEOMETRY] + [getattr(local, n) for n in _GEOMETRY]
    fits = all(t.dtype == torch.float32 and t.is_contiguous() for t in tensors)
    which = resolve_backend(backend, gi.device, fits)
    if which == "numba":
        _fusion_numba.fuse_pairs_numba(glob, local, li.contiguous(), gi.contiguous())
    else:
        fuse_pairs_torch(glob, local, li, gi)


def fuse_pairs_and_caches(glob, local, li: torch.Tensor, gi: torch.Tensor, entry: torch.Tensor,
                          sem_idx: torch.Tensor, sem_w: torch.Tensor, backend: str = "auto") -> bool:
    """:func:`fuse_pairs` and Algorithm 1 on float32 sparse caches (``fields.SparseField``, as its
    ``fuse_rows``) in one numba pass that gathers the pairs' confidences once for both; the same
    arithmetic, op for op. ``entry`` [N] int64: the codebook entry of each local Gaussian (-1 = none);
    ``sem_idx`` [M, S] int32 / ``sem_w`` [M, S] float32: the caches, written in place (the caller
    announced the rows: ``will_write``). Returns False, with nothing done, where the numba kernel does
    not apply (then the caller runs the two steps)."""
    tensors = [glob[n] for n in _GEOMETRY] + [getattr(local, n) for n in _GEOMETRY] + [sem_w]
    fits = (all(t.dtype == torch.float32 and t.is_contiguous() for t in tensors) and sem_idx.dtype == torch.int32
            and sem_idx.is_contiguous() and entry.dtype == torch.int64)
    if not fits or resolve_backend(backend, gi.device, fits) != "numba":
        return False
    if li.numel():
        _fusion_numba.fuse_pairs_caches_numba(glob, local, li.contiguous(), gi.contiguous(), entry.contiguous(),
                                              sem_idx, sem_w)
    return True


def morton_codes(cell: torch.Tensor, width: int) -> torch.Tensor:
    """[N] int64 Morton (Z-order) codes of grid cells ``cell`` [N] int64 of a grid ``width`` cells wide
    (row and column bits interleaved, the row's above the column's; rows and columns < 2^16)."""
    def spread(x):
        x = x & 0xFFFF
        x = (x | (x << 8)) & 0x00FF00FF
        x = (x | (x << 4)) & 0x0F0F0F0F
        x = (x | (x << 2)) & 0x33333333
        return (x | (x << 1)) & 0x55555555
    return (spread(cell // width) << 1) | spread(cell % width)


_MORTON_ORDERS: dict[tuple[int, int], torch.Tensor] = {}
"""The cells of an (h, w) grid in Morton order, per grid shape (a few shapes per process)."""


def morton_order(grid: tuple[int, int]) -> torch.Tensor:
    """[h*w] int64 cells of the grid (h, w) sorted by :func:`morton_codes` (CPU; cached per shape)."""
    order = _MORTON_ORDERS.get(grid)
    if order is None:
        h, w = grid
        order = torch.argsort(morton_codes(torch.arange(h * w), w))
        if len(_MORTON_ORDERS) < 16:
            _MORTON_ORDERS[grid] = order
    return order


def unpaired_in_morton_order(local, li: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """[n] int64 ids of the local Gaussians not in ``li`` (the pairs' local ids), sorted by the Morton
    code of their cells: the order in which the map appends them, so that a block of consecutive rows
    (``BlockBounds``) is a compact patch of the frame, not a strip across it. The codes are unique,
    so both backends give the same order."""
    which = resolve_backend(backend, local.cell.device, True)
    if which == "numba":
        return _fusion_numba.unpaired_morton_numba(local.cell, li, morton_order(local.grid))
    keep = torch.ones(len(local), dtype=torch.bool, device=local.cell.device)
    keep[li] = False
    new = torch.nonzero(keep).squeeze(1)
    return new.index_select(0, torch.argsort(morton_codes(local.cell.index_select(0, new), local.grid[1])))


def codebook_entries(instance: torch.Tensor, ids: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """[N] int64 codebook entry of each local Gaussian: ``ids[instance]`` where ``instance`` [N] int64 is
    >= 0, -1 where it is -1 (no instance); ``ids`` [M_t] int64, the frame's instances' entries. "auto":
    one numba pass on the CPU (three [N] torch temporaries otherwise)."""
    if resolve_backend(backend, instance.device, ids.device == instance.device) == "numba":
        return _fusion_numba.entries_numba(instance, ids)
    return torch.where(instance >= 0, ids[instance.clamp_min(0)], torch.full_like(instance, -1))
