"""Top-k Gaussians and 3D boxes of the best-matching regions of a per-Gaussian score."""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage


def top_k(means: torch.Tensor, scores: torch.Tensor, k: int) -> list[dict]:
    """``means`` [M, 3], ``scores`` [M] -> the k best as dicts (index, xyz, score)."""
    k = min(int(k), int(scores.shape[0]))
    if k <= 0:
        return []
    val, idx = torch.topk(scores, k)
    xyz = means[idx].cpu().numpy()
    return [
        {"index": int(i), "xyz": [round(float(c), 5) for c in p], "score": float(v)}
        for i, p, v in zip(idx.tolist(), xyz, val.tolist(), strict=True)
    ]


def candidate_count(n_pos: int, quantile: float = 0.98, min_count: int = 10, max_points: int = 50_000) -> int:
    """How many of the best-scoring Gaussians are box candidates, given ``n_pos`` positive scores (0 = none)."""
    if n_pos < min_count:
        return 0
    return min(max(min_count, int(np.ceil((1.0 - quantile) * n_pos))), max_points, n_pos)


def region_boxes(means: torch.Tensor, scores: torch.Tensor, n_boxes: int = 3, quantile: float = 0.98,
                 voxel: float = 0.05, min_count: int = 10, max_cells: int = 4_000_000,
                 max_points: int = 50_000) -> list[dict]:
    """Axis-aligned boxes of the connected regions of high-scoring Gaussians.

    The best ``1 - quantile`` of the positively scoring Gaussians (at most ``max_points``) are voxelised at ``voxel``
    metres; 26-connected components of at least ``min_count`` Gaussians are regions, ranked by
    their summed score. Returns up to ``n_boxes`` dicts (min, max, center, score = mean, count).
    """
    if n_boxes <= 0 or scores.numel() == 0:
        return []
    k = candidate_count(int((scores > 0).sum()), quantile, min_count, max_points)
    if k == 0:
        return []
    val_t, sel = torch.topk(scores, k)                   # the best (1 - quantile) of the positive scores
    return boxes_of_points(means[sel].cpu().numpy(), val_t.cpu().numpy(), n_boxes, voxel, min_count, max_cells)


def boxes_of_points(pts: np.ndarray, val: np.ndarray, n_boxes: int = 3, voxel: float = 0.05, min_count: int = 10,
                    max_cells: int = 4_000_000) -> list[dict]:
    """Boxes of the 26-connected regions of candidate points ``pts`` [P, 3] with scores ``val`` [P]."""
    if n_boxes <= 0 or len(pts) < min_count:
        return []
    pts = np.asarray(pts, np.float64)
    val = np.asarray(val, np.float64)
    lo = pts.min(0)
    extent = pts.max(0) - lo
    while np.prod(np.floor(extent / voxel) + 1) > max_cells:
        voxel *= 2
    cell = np.floor((pts - lo) / voxel).astype(np.int64)
    shape = tuple(cell.max(0) + 1)
    grid = np.zeros(shape, dtype=bool)
    grid[tuple(cell.T)] = True
    labels, n = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
    if n == 0:
        return []
    comp = labels[tuple(cell.T)] - 1                       # [P] component of each Gaussian
    count = np.bincount(comp, minlength=n)
    total = np.bincount(comp, weights=val, minlength=n)
    order = [c for c in np.argsort(-total) if count[c] >= min_count][:n_boxes]
    boxes = []
    for c in order:
        p = pts[comp == c]
        bmin, bmax = p.min(0), p.max(0)
        boxes.append({
            "min": bmin.round(4).tolist(), "max": bmax.round(4).tolist(),
            "center": ((bmin + bmax) / 2).round(4).tolist(),
            "score": float(total[c] / count[c]), "count": int(count[c]),
        })
    return boxes
