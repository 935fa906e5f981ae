"""Memory accounting of the semantic map (supp. table "Ablations on memory efficiency of sparse
coefficient field").

The semantic part of the map is the sparse coefficient field plus the CLIP global codebook:

* field: per Gaussian, L-1 live (index, weight) slots. The L-th slot of Algorithm 1 is scratch
  used only while fusing, so it is not stored: ``M * (L-1) * (index bytes + weight bytes)``;
* codebook: ``K * D * codebook bytes``.

The baseline is a dense D-dim float32 feature per Gaussian, ``M * D * 4`` bytes, and the
compression ratio is dense / (field + codebook). Sizes are plain byte counts; the benchmarks
print MB = 1e6 bytes (MiB = 2^20 bytes where noted). At paper scale (M = 3.2M, K = 8.7K,
D = 768, L = 6) float32 storage gives 154.7 MB = 147.5 MiB and 63.5x (the paper's 148 "MB" and
63x are MiB), float16 weights + float16 codebook give 109.4 MB and 89.9x; the quantised field (int16 ids, uint8
weights, float16 fusion scale) with an 11-bit packed codebook 63.6 MB.
"""

from __future__ import annotations

import numpy as np
import torch

from . import packed_codebook
from .errors import ConfigError

__all__ = [
    "codebook_bytes",
    "compression_ratio",
    "dense_feature_bytes",
    "dtype_bytes",
    "memory_report",
    "semantic_field_bytes",
    "tensor_bytes",
]


def dtype_bytes(dtype: str | torch.dtype | np.dtype | type) -> int:
    """Bytes per element of a dtype given as a name ("float16"), a torch dtype or a numpy dtype."""
    if isinstance(dtype, torch.dtype):
        return torch.empty((), dtype=dtype).element_size()
    if isinstance(dtype, str):
        name = dtype.removeprefix("torch.")
        if name == "bfloat16":
            return 2
        candidate = getattr(torch, name, None)
        if isinstance(candidate, torch.dtype):
            return torch.empty((), dtype=candidate).element_size()
    try:
        return int(np.dtype(dtype).itemsize)
    except TypeError:
        raise ConfigError("dtype", f"got {dtype!r}, expected a dtype name, torch.dtype or numpy dtype") from None


def _count(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ConfigError(name, f"got {value!r}, expected an integer >= 0")
    return int(value)


def semantic_field_bytes(
    num_gaussians: int,
    cache_length: int,
    index_dtype: str | torch.dtype = "int32",
    weight_dtype: str | torch.dtype = "float32",
) -> int:
    """Bytes of the stored sparse coefficient field: ``M * (L-1) * (index + weight bytes)``."""
    m = _count("num_gaussians", num_gaussians)
    length = _count("cache_length", cache_length)
    if length < 2:
        raise ConfigError("cache_length", f"got {cache_length!r}, expected an integer >= 2")
    return m * (length - 1) * (dtype_bytes(index_dtype) + dtype_bytes(weight_dtype))


def codebook_bytes(num_entries: int, dim: int, dtype: str | torch.dtype = "float32") -> int:
    """Bytes of the CLIP global codebook: ``K * D * element bytes``; a packed codebook ("int8" ..
    "int12", :mod:`embodiedsplat.packed_codebook`): ``K * (ceil(D * N / 8) + 4)`` (codes + float32 scale)."""
    bits = packed_codebook.bits_of(dtype) if isinstance(dtype, str) else None
    if bits is not None:
        return _count("num_entries", num_entries) * packed_codebook.entry_bytes(_count("dim", dim), bits)
    return _count("num_entries", num_entries) * _count("dim", dim) * dtype_bytes(dtype)


def dense_feature_bytes(num_gaussians: int, dim: int, dtype: str | torch.dtype = "float32") -> int:
    """Bytes of the dense baseline: one D-dim feature per Gaussian (float32 unless told)."""
    return _count("num_gaussians", num_gaussians) * _count("dim", dim) * dtype_bytes(dtype)


def compression_ratio(
    num_gaussians: int,
    cache_length: int,
    num_entries: int,
    dim: int,
    index_dtype: str | torch.dtype = "int32",
    weight_dtype: str | torch.dtype = "float32",
    codebook_dtype: str | torch.dtype = "float32",
) -> float:
    """Dense float32 feature bytes / (field + codebook bytes); 0.0 for an empty map."""
    dense = dense_feature_bytes(num_gaussians, dim)
    semantic = semantic_field_bytes(num_gaussians, cache_length, index_dtype, weight_dtype) + codebook_bytes(
        num_entries, dim, codebook_dtype
    )
    return dense / semantic if dense and semantic else 0.0


def tensor_bytes(*tensors: torch.Tensor | np.ndarray | None) -> int:
    """Total bytes held by the given tensors / arrays (``None`` counts 0), e.g. the geometry."""
    total = 0
    for t in tensors:
        if t is None:
            continue
        if isinstance(t, torch.Tensor):
            total += t.numel() * t.element_size()
        else:
            total += int(np.asarray(t).nbytes)
    return total


def memory_report(
    num_gaussians: int,
    cache_length: int,
    index_dtype: str | torch.dtype,
    weight_dtype: str | torch.dtype,
    num_entries: int,
    dim: int,
    codebook_dtype: str | torch.dtype = "float32",
    geometry_bytes: int = 0,
    feature_field_bytes: int | None = None,
    scale_bytes: int | None = None,
) -> dict:
    """The memory block of ``OnlineMapper.stats()``.

    Returns a dict of ints (bytes) and one float: ``geometry_bytes``, ``sparse_field_bytes``,
    ``codebook_bytes``, ``semantic_bytes`` (field + codebook [+ feature fields]),
    ``dense_equivalent_bytes`` (M x D float32) and ``compression_ratio`` (dense / semantic, 0.0 for
    an empty map). With ``feature_field_bytes`` (bytes of per-Gaussian feature fields kept beside the
    sparse field, e.g. the dense baseline's ``M x D`` features) the dict also has
    ``dense_feature_bytes`` = that, and ``semantic_bytes`` includes it. ``scale_bytes``: the
    quantised field's per-Gaussian fusion scale (``embodiedsplat.quantized``): when given, the dict
    also has ``sparse_scale_bytes`` = that, and ``semantic_bytes`` includes it.
    """
    field = semantic_field_bytes(num_gaussians, cache_length, index_dtype, weight_dtype)
    book = codebook_bytes(num_entries, dim, codebook_dtype)
    dense = dense_feature_bytes(num_gaussians, dim)
    extra = 0 if feature_field_bytes is None else _count("feature_field_bytes", feature_field_bytes)
    scale = 0 if scale_bytes is None else _count("scale_bytes", scale_bytes)
    semantic = field + book + extra + scale
    report = {
        "geometry_bytes": _count("geometry_bytes", geometry_bytes),
        "sparse_field_bytes": field,
        "codebook_bytes": book,
        "semantic_bytes": semantic,
        "dense_equivalent_bytes": dense,
        "compression_ratio": dense / semantic if dense and semantic else 0.0,
    }
    if feature_field_bytes is not None:
        report["dense_feature_bytes"] = extra
    if scale_bytes is not None:
        report["sparse_scale_bytes"] = scale
    return report
