"""Sparse weighted-sum kernels over the sparse coefficient field (placeholder torch path)."""

from __future__ import annotations

import torch


def sparse_weighted_sum(idx: torch.Tensor, w: torch.Tensor, table: torch.Tensor, out=None) -> torch.Tensor:
    """idx [M, S] int, w [M, S] float (live iff > 0), table [K, Q] -> [M, Q] float32 renormalised sum."""
    wf = w.float().clamp_min(0)
    total = wf.sum(1, keepdim=True)
    wn = torch.where(total > 0, wf / total.clamp_min(1e-30), torch.zeros_like(wf))
    res = torch.zeros(idx.shape[0], table.shape[1], dtype=torch.float32, device=table.device)
    for j in range(idx.shape[1]):
        res += wn[:, j : j + 1] * table[idx[:, j].long()].float()
    if out is not None:
        out.copy_(res)
        return out
    return res


def sparse_weighted_argmax(idx: torch.Tensor, w: torch.Tensor, table: torch.Tensor):
    """Same inputs -> (labels [M] int64, values [M] float32); rows with no live slot -> (-1, 0)."""
    res = sparse_weighted_sum(idx, w, table)
    values, labels = res.max(1)
    dead = (w.float() > 0).sum(1) == 0
    labels = torch.where(dead, torch.full_like(labels, -1), labels)
    values = torch.where(dead, torch.zeros_like(values), values)
    return labels, values
