"""A small Res16UNet-like sparse voxel U-Net with memory-adapter injection points (Sec. 4.2, supp. A).

Three levels (tensor strides 1, 2, 4: 8, 16, 32 cm voxels at the default 8 cm), one residual block
per level on the way down and up, skip connections by concatenation. The paper uses Minkowski
Res16UNet18A (4 levels, 2-3 blocks each, 32-256 channels); this one is smaller so that a CPU can
train and run it inside a session. Normalisation is a per-voxel LayerNorm: independent of how many
voxels a keyframe has, deterministic, and the same in training and inference.

The memory adapter (xu2024memory) adds, at levels 1 and 2, a zero-initialised projection of the
global map's stored 3D features pooled in each local voxel (see :class:`MemoryAdapter`).
"""

from __future__ import annotations

import torch
from torch import nn

from .sparse_conv import CoordIndex, DownConv3d, SparseVoxels, SubmanifoldConv3d, UpConv3d, parent_coords, unique_coords


class ResBlock(nn.Module):
    """relu(x + LN(conv(relu(LN(conv(x)))))) on one voxel set (3^3 submanifold convolutions)."""

    def __init__(self, ch: int):
        super().__init__()
        self.conv1, self.conv2 = SubmanifoldConv3d(ch, ch), SubmanifoldConv3d(ch, ch)
        self.norm1, self.norm2 = nn.LayerNorm(ch), nn.LayerNorm(ch)

    def forward(self, x: SparseVoxels, nbr: torch.Tensor) -> SparseVoxels:
        h = torch.relu(self.norm1(self.conv1(x, nbr).feats))
        h = self.norm2(self.conv2(x.with_feats(h), nbr).feats)
        return x.with_feats(torch.relu(x.feats + h))


class MemoryAdapter(nn.Module):
    """Injects the global map's memory into one level of the U-Net.

    The memory is the previous map's Gaussian centres ``[G, 3]`` with their stored 3D features
    ``[G, D_mem]``; per local voxel of the level, the mean memory feature of the map Gaussians in the
    same voxel (and a 0/1 "has memory" flag) go through a small MLP whose last layer starts at zero,
    so a U-Net trained without the adapter is unchanged until the adapter is trained (stage 2).
    """

    def __init__(self, mem_dim: int, ch: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(mem_dim + 1, ch), nn.ReLU(), nn.Linear(ch, ch))
        nn.init.zeros_(self.mlp[2].weight)
        nn.init.zeros_(self.mlp[2].bias)

    def forward(self, x: SparseVoxels, cells: torch.Tensor, pooled: torch.Tensor) -> SparseVoxels:
        """``cells`` [V_m, 3] int64 memory voxels at ``x.stride``, ``pooled`` [V_m, D_mem] their mean features."""
        if cells.shape[0] == 0:
            return x
        rows = CoordIndex(cells).lookup(x.coords)
        has = (rows >= 0).to(pooled.dtype)[:, None]
        m = torch.cat([pooled, pooled.new_zeros((1, pooled.shape[1]))], 0)[torch.where(rows < 0, cells.shape[0], rows)]
        return x.with_feats(x.feats + self.mlp(torch.cat([m, has], 1)))


def pool_memory(coords0: torch.Tensor, feats: torch.Tensor, strides: tuple[int, ...]) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Memory points (voxel coordinates [G, 3] int64 at stride 1, features [G, D]) -> per stride in
    ``strides`` (increasing powers of 2) the occupied voxels and their mean features. Each level is
    pooled from the previous one (count-weighted), so the G points are hashed once."""
    out = []
    s, c, f = 1, coords0, feats
    w = feats.new_ones((feats.shape[0],))
    for target in strides:
        while s < target:
            c, s = parent_coords(c, s), 2 * s
        cells, inv = unique_coords(c)
        n = cells.shape[0]
        wsum = w.new_zeros((n,)).index_add(0, inv, w)
        f = f.new_zeros((n, f.shape[1])).index_add(0, inv, f * w[:, None]) / wsum[:, None]
        c, w = cells, wsum
        out.append((cells, f))
    return out


class SparseUNet(nn.Module):
    """[V, C_in] voxel features (stride 1) -> [V, C_out] voxel features, optionally with memory.

    Args:
        cin: input channels; ch: channels per level (3 levels); cout: output channels; mem_dim: the
            memory feature dimension of the adapters.
    """

    def __init__(self, cin: int, ch: tuple[int, int, int], cout: int, mem_dim: int):
        super().__init__()
        c0, c1, c2 = ch
        self.stem = SubmanifoldConv3d(cin, c0)
        self.stem_norm = nn.LayerNorm(c0)
        self.enc0 = ResBlock(c0)
        self.down1, self.norm1, self.enc1 = DownConv3d(c0, c1), nn.LayerNorm(c1), ResBlock(c1)
        self.down2, self.norm2, self.enc2 = DownConv3d(c1, c2), nn.LayerNorm(c2), ResBlock(c2)
        self.up2, self.mix1, self.dec1 = UpConv3d(c2, c1), nn.Linear(2 * c1, c1), ResBlock(c1)
        self.up1, self.mix0, self.dec0 = UpConv3d(c1, c0), nn.Linear(2 * c0, c0), ResBlock(c0)
        self.out = nn.Linear(c0, cout)
        self.adapter1, self.adapter2 = MemoryAdapter(mem_dim, c1), MemoryAdapter(mem_dim, c2)

    def forward(self, x: SparseVoxels, memory: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """``memory``: (mem_coords0 [G, 3] int64, mem_feats [G, D_mem]) or None (no adapter)."""
        levels = pool_memory(*memory, (2, 4)) if memory is not None and memory[0].shape[0] else None
        nbr0 = self.stem.neighbours(x)
        x0 = x.with_feats(torch.relu(self.stem_norm(self.stem(x, nbr0).feats)))
        x0 = self.enc0(x0, nbr0)
        x1 = self.down1(x0)
        x1 = x1.with_feats(torch.relu(self.norm1(x1.feats)))
        if levels is not None:
            x1 = self.adapter1(x1, *levels[0])
        nbr1 = self.enc1.conv1.neighbours(x1)
        x1 = self.enc1(x1, nbr1)
        x2 = self.down2(x1)
        x2 = x2.with_feats(torch.relu(self.norm2(x2.feats)))
        if levels is not None:
            x2 = self.adapter2(x2, *levels[1])
        x2 = self.enc2(x2, self.enc2.conv1.neighbours(x2))
        y1 = torch.relu(self.mix1(torch.cat([self.up2(x2, x1), x1.feats], 1)))
        y1 = self.dec1(x1.with_feats(y1), nbr1)
        y0 = torch.relu(self.mix0(torch.cat([self.up1(y1, x0), x0.feats], 1)))
        y0 = self.dec0(x0.with_feats(y0), nbr0)
        return self.out(y0.feats)
