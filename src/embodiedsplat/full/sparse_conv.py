"""Pure-torch sparse voxel convolution (the building block of the full variant's 3D U-Net).

No maintained sparse-convolution library both installs and runs here (see docs/full-variant.md), so
this is a small gather-matmul implementation that runs unchanged on CPU and CUDA:

* voxel coordinates are int64 ``[N, 3]`` in units of the finest voxel; a tensor at *tensor stride*
  ``s`` holds coordinates that are multiples of ``s`` (MinkowskiEngine's convention);
* :class:`CoordIndex` hashes coordinates into one int64 key each and finds neighbours with a sorted
  ``searchsorted`` (no Python loop over voxels);
* a convolution gathers, for every output voxel, the input features at each kernel offset (a zero
  row where the neighbour is absent) into ``[N_out, K, C_in]`` and does one matmul with the
  ``[K * C_in, C_out]`` weight. Autograd differentiates the gather (its backward is a scatter-add).

Three layers: :class:`SubmanifoldConv3d` (3^3 kernel, output = input coordinates),
:class:`DownConv3d` (2^3 kernel, stride 2: the unique parent voxels) and :class:`UpConv3d`
(transposed 2^3 kernel, stride 2, onto a given finer coordinate set, e.g. the encoder's skip).
tests/test_full_sparse_conv.py checks each against ``torch.nn.functional.conv3d`` /
``conv_transpose3d`` on the densified grid in float64.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

_BITS = 20
_OFFSET = 1 << (_BITS - 1)
COORD_LIMIT = _OFFSET - 4
"""Coordinates must lie in [-COORD_LIMIT, COORD_LIMIT] (20 bits per axis in the int64 key)."""


def coord_keys(coords: torch.Tensor) -> torch.Tensor:
    """[N, 3] int64 voxel coordinates -> [N] int64 keys (one per coordinate, order-preserving per axis)."""
    c = coords + _OFFSET
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def keys_to_coords(keys: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`coord_keys`: [N] int64 keys -> [N, 3] int64 coordinates."""
    mask = (1 << _BITS) - 1
    return torch.stack([(keys >> (2 * _BITS)) & mask, (keys >> _BITS) & mask, keys & mask], 1) - _OFFSET


def unique_coords(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """[N, 3] int64 -> (unique coordinates [V, 3] in lexicographic order, inverse [N] int64).

    The same as ``torch.unique(coords, dim=0, return_inverse=True)``, through the 1-D keys (much
    faster on CPU than the row-wise unique)."""
    keys, inverse = torch.unique(coord_keys(coords), return_inverse=True)
    return keys_to_coords(keys), inverse


class CoordIndex:
    """Lookup of voxel coordinates -> row numbers of one coordinate set.

    Args:
        coords: [N, 3] int64 unique voxel coordinates.
    """

    def __init__(self, coords: torch.Tensor):
        keys = coord_keys(coords)
        self.sorted_keys, self.order = torch.sort(keys)
        self.size = int(coords.shape[0])

    def lookup(self, query: torch.Tensor) -> torch.Tensor:
        """[Q, 3] int64 coordinates -> [Q] int64 row numbers, -1 where the coordinate is absent."""
        if self.size == 0:
            return torch.full((query.shape[0],), -1, dtype=torch.int64, device=query.device)
        q = coord_keys(query)
        pos = torch.searchsorted(self.sorted_keys, q).clamp_max(self.size - 1)
        hit = self.sorted_keys[pos] == q
        return torch.where(hit, self.order[pos], torch.full_like(pos, -1))


class SparseVoxels:
    """Features on a set of voxels: ``coords`` [N, 3] int64 (unique, multiples of ``stride``),
    ``feats`` [N, C] float, ``stride`` the tensor stride. The coordinate index is built once, lazily."""

    def __init__(self, coords: torch.Tensor, feats: torch.Tensor, stride: int = 1, index: CoordIndex | None = None):
        self.coords, self.feats, self.stride = coords, feats, int(stride)
        self._index = index

    @property
    def index(self) -> CoordIndex:
        if self._index is None:
            self._index = CoordIndex(self.coords)
        return self._index

    def with_feats(self, feats: torch.Tensor) -> SparseVoxels:
        """The same voxels (and index) with other features."""
        return SparseVoxels(self.coords, feats, self.stride, self._index)

    def __len__(self) -> int:
        return int(self.coords.shape[0])


def _gather(feats: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """feats [N, C], rows [Q, K] int64 (-1 = absent) -> [Q, K * C] with zero rows for absent ones."""
    padded = torch.cat([feats, feats.new_zeros((1, feats.shape[1]))], 0)
    rows = torch.where(rows < 0, feats.shape[0], rows)
    return padded[rows.reshape(-1)].reshape(rows.shape[0], -1)


def _init_weight(k: int, cin: int, cout: int) -> nn.Parameter:
    w = torch.empty(k, cin, cout)
    bound = 1.0 / math.sqrt(k * cin)
    nn.init.uniform_(w, -bound, bound)
    return nn.Parameter(w)


KERNEL_3 = torch.tensor(list(itertools.product((-1, 0, 1), repeat=3)), dtype=torch.int64)
"""[27, 3] offsets of the 3^3 kernel, x slowest (the order of conv3d's weight [.., kx, ky, kz])."""
KERNEL_2 = torch.tensor(list(itertools.product((0, 1), repeat=3)), dtype=torch.int64)
"""[8, 3] offsets of the 2^3 stride-2 kernels, x slowest."""


class SubmanifoldConv3d(nn.Module):
    """3^3 convolution evaluated at the input voxels only (submanifold: the active set does not grow).

    ``weight`` [27, C_in, C_out]: ``weight[k]`` multiplies the input at ``coord + KERNEL_3[k] * stride``.
    """

    def __init__(self, cin: int, cout: int, bias: bool = True):
        super().__init__()
        self.weight = _init_weight(27, cin, cout)
        self.bias = nn.Parameter(torch.zeros(cout)) if bias else None

    def neighbours(self, x: SparseVoxels) -> torch.Tensor:
        """[N, 27] int64 rows of each voxel's kernel neighbours (-1 = absent)."""
        off = KERNEL_3.to(x.coords.device) * x.stride
        q = (x.coords[:, None, :] + off[None]).reshape(-1, 3)
        return x.index.lookup(q).reshape(-1, 27)

    def forward(self, x: SparseVoxels, nbr: torch.Tensor | None = None) -> SparseVoxels:
        nbr = self.neighbours(x) if nbr is None else nbr
        out = _gather(x.feats, nbr) @ self.weight.reshape(-1, self.weight.shape[2])
        if self.bias is not None:
            out = out + self.bias
        return x.with_feats(out)


def parent_coords(coords: torch.Tensor, stride: int) -> torch.Tensor:
    """[N, 3] int64 coordinates at tensor stride ``stride`` -> their parents at ``2 * stride``."""
    return torch.div(coords, 2 * stride, rounding_mode="floor") * (2 * stride)


class DownConv3d(nn.Module):
    """2^3 convolution with stride 2: output voxels are the unique parents of the input voxels;
    ``weight[k]`` multiplies the child at ``parent + KERNEL_2[k] * stride``."""

    def __init__(self, cin: int, cout: int, bias: bool = True):
        super().__init__()
        self.weight = _init_weight(8, cin, cout)
        self.bias = nn.Parameter(torch.zeros(cout)) if bias else None

    def forward(self, x: SparseVoxels) -> SparseVoxels:
        parents = unique_coords(parent_coords(x.coords, x.stride))[0]  # sorted: deterministic order
        off = KERNEL_2.to(x.coords.device) * x.stride
        rows = x.index.lookup((parents[:, None, :] + off[None]).reshape(-1, 3)).reshape(-1, 8)
        out = _gather(x.feats, rows) @ self.weight.reshape(-1, self.weight.shape[2])
        if self.bias is not None:
            out = out + self.bias
        return SparseVoxels(parents, out, 2 * x.stride)


class UpConv3d(nn.Module):
    """Transposed 2^3 convolution with stride 2 onto a finer coordinate set ``target`` (stride
    ``x.stride / 2``): the child at ``parent + KERNEL_2[k] * s`` gets ``x[parent] @ weight[k]``."""

    def __init__(self, cin: int, cout: int, bias: bool = True):
        super().__init__()
        self.weight = _init_weight(8, cin, cout)
        self.bias = nn.Parameter(torch.zeros(cout)) if bias else None

    def forward(self, x: SparseVoxels, target: SparseVoxels) -> torch.Tensor:
        """[N_target, C_out] features on ``target``'s voxels (a child whose parent is absent gets the bias)."""
        s = target.stride
        if x.stride != 2 * s:
            raise ValueError(f"UpConv3d: input stride {x.stride}, target stride {s}: expected 2x")
        parents = parent_coords(target.coords, s)
        k = (torch.div(target.coords - parents, s, rounding_mode="floor") * torch.tensor([4, 2, 1], device=parents.device)).sum(1)
        prow = x.index.lookup(parents)
        cout = self.weight.shape[2]
        # every parent's 8 candidate outputs in one matmul, then each child picks its own
        y = x.feats @ self.weight.permute(1, 0, 2).reshape(self.weight.shape[1], 8 * cout)  # [N_x, 8 * C_out]
        y = _gather(y, prow[:, None]).reshape(-1, 8, cout)
        out = y[torch.arange(y.shape[0], device=y.device), k]
        if self.bias is not None:
            out = out + self.bias
        return out


def voxelize(points: torch.Tensor, voxel_size: float) -> tuple[torch.Tensor, torch.Tensor]:
    """[N, 3] float points -> (coords [V, 3] int64 unique sorted voxels, inverse [N] int64 voxel of each point).

    Raises ValueError when a coordinate would overflow the key (points farther than ~26 km at 5 cm).
    """
    c = torch.floor(points / voxel_size).to(torch.int64)
    if c.numel() and int(c.abs().max()) > COORD_LIMIT // 8:
        raise ValueError(f"voxelize: coordinates beyond {COORD_LIMIT // 8} voxels of {voxel_size} m")
    return unique_coords(c)


def scatter_mean(values: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """Mean of ``values`` [N, C] per ``index`` [N] int64 in [0, n) -> [n, C] (0 where empty)."""
    out = values.new_zeros((n, values.shape[1])).index_add(0, index, values)
    cnt = values.new_zeros((n,)).index_add(0, index, values.new_ones((values.shape[0],)))
    return out / cnt.clamp_min(1.0)[:, None]
