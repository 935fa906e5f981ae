"""Shared, vectorised helpers: mask pooling of dense feature maps and batched box crops."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["cell_coverage", "pool_cells", "instance_boxes", "segment_areas", "crop_boxes", "resize_to_multiple"]


def resize_to_multiple(H: int, W: int, max_side: int, multiple: int) -> tuple[int, int]:
    """(h, w) with the longer side about ``max_side`` (never upscaled), both multiples of ``multiple``."""
    scale = min(1.0, max_side / max(H, W))
    h = max(multiple, round(H * scale / multiple) * multiple)
    w = max(multiple, round(W * scale / multiple) * multiple)
    return h, w


def cell_coverage(instance_ids: torch.Tensor, grid: tuple[int, int], num: int) -> torch.Tensor:
    """Fraction of each feature-map cell covered by each instance.

    Args:
        instance_ids: [H, W] int64, ids 0..num-1, -1 none.
        grid: (gh, gw) of the feature map, which covers the image uniformly.
        num: M.
    Returns:
        [M, gh * gw] float32, rows sum to (instance area / cell area).
    """
    H, W = instance_ids.shape
    gh, gw = grid
    dev = instance_ids.device
    rows = torch.arange(H, device=dev) * gh // H  # [H]
    cols = torch.arange(W, device=dev) * gw // W  # [W]
    cell = (rows[:, None] * gw + cols[None, :]).reshape(-1)
    ids = instance_ids.reshape(-1)
    keep = ids >= 0
    C = gh * gw
    counts = torch.bincount(ids[keep] * C + cell[keep], minlength=num * C).to(torch.float32)
    per_cell = torch.bincount(cell, minlength=C).to(torch.float32).clamp_min(1)
    return counts.reshape(num, C) / per_cell


def pool_cells(coverage: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Coverage-weighted mean of cell features, unit-normalised: [M, C] x [C, D] -> [M, D]."""
    pooled = coverage.to(cells.dtype) @ cells
    return F.normalize(pooled, dim=-1, eps=1e-12)


def instance_boxes(instance_ids: torch.Tensor, num: int) -> torch.Tensor:
    """Tight pixel boxes [M, 4] float32 (x0, y0, x1, y1), x1/y1 exclusive (an id no pixel has:
    (H + W, H + W, 0, 0)). On the CPU by ``scipy.ndimage.find_objects`` (one pass in C), else by
    scatter-reduce."""
    H, W = instance_ids.shape
    if instance_ids.device.type == "cpu" and num > 0:
        from scipy import ndimage

        lab = (instance_ids.numpy().astype(np.int32, copy=False) + 1).clip(0, num)  # 0 = none
        out = np.tile(np.array([H + W, H + W, 0, 0], np.float32), (num, 1))
        for i, sl in enumerate(ndimage.find_objects(lab, max_label=num)):
            if sl is not None:
                out[i] = (sl[1].start, sl[0].start, sl[1].stop, sl[0].stop)
        return torch.from_numpy(out)
    return _boxes_scatter(instance_ids, num)


def segment_areas(instance_ids: torch.Tensor, num: int) -> torch.Tensor:
    """Pixels per instance: [H, W] int64 ids (-1 = none; lower values are ignored too) -> [num] int64.
    One bincount over ``id + 1`` (no masked copy of the valid pixels)."""
    return torch.bincount((instance_ids.reshape(-1) + 1).clamp_(min=0), minlength=num + 1)[1 : num + 1]


def _boxes_scatter(instance_ids: torch.Tensor, num: int) -> torch.Tensor:
    """:func:`instance_boxes` by scatter-reduce (any device)."""
    H, W = instance_ids.shape
    ids = instance_ids.reshape(-1)
    keep = ids >= 0
    dev = instance_ids.device
    ys = torch.arange(H, device=dev).repeat_interleave(W)[keep]
    xs = torch.arange(W, device=dev).repeat(H)[keep]
    idk = ids[keep]
    big = torch.full((num,), H + W, device=dev, dtype=torch.int64)
    small = torch.full((num,), -1, device=dev, dtype=torch.int64)
    x0 = big.scatter_reduce(0, idk, xs, "amin")
    y0 = big.scatter_reduce(0, idk, ys, "amin")
    x1 = small.scatter_reduce(0, idk, xs, "amax") + 1
    y1 = small.scatter_reduce(0, idk, ys, "amax") + 1
    return torch.stack([x0, y0, x1, y1], 1).to(torch.float32)


def crop_boxes(
    image: torch.Tensor, boxes: torch.Tensor, size: int, margin: float = 0.1, square: bool = True
) -> torch.Tensor:
    """Bilinear crops of boxes, resized to ``size`` x ``size``, in one batched ``grid_sample``.

    Args:
        image: [3, H, W] float.
        boxes: [M, 4] (x0, y0, x1, y1) pixels, x1/y1 exclusive.
        margin: relative context added on each side.
        square: grow the shorter side so that crops keep their aspect ratio.
    Returns:
        [M, 3, size, size] (border pixels repeated outside the image).
    """
    _, H, W = image.shape
    M = boxes.shape[0]
    boxes = boxes.to(image.device, image.dtype)
    c = (boxes[:, :2] + boxes[:, 2:]) / 2  # [M, 2] centres (pixel units, edges at 0 and W)
    half = (boxes[:, 2:] - boxes[:, :2]).clamp_min(1) / 2 * (1 + 2 * margin)
    if square:
        half = half.max(dim=1, keepdim=True).values.expand(-1, 2)
    t = torch.linspace(-1, 1, size, device=image.device, dtype=image.dtype) * (size - 1) / size
    gx = c[:, 0, None] + half[:, 0, None] * t[None]  # [M, size] pixel x (edge convention)
    gy = c[:, 1, None] + half[:, 1, None] * t[None]
    nx = gx / W * 2 - 1  # align_corners=False normalisation
    ny = gy / H * 2 - 1
    grid = torch.stack([nx[:, None, :].expand(M, size, size), ny[:, :, None].expand(M, size, size)], -1)
    src = image[None].expand(M, -1, -1, -1)
    return F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=False)
