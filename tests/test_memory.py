"""Memory accounting (embodiedsplat.memory) against hand-computed figures and real tensor sizes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from embodiedsplat import memory
from embodiedsplat.errors import ConfigError

M, K, D, L = 3_200_000, 8_700, 768, 6  # paper scale (supp. table, scene0000_01)


def test_paper_scale_float32():
    field = memory.semantic_field_bytes(M, L, "int32", "float32")
    assert field == M * 5 * (4 + 4) == 128_000_000
    book = memory.codebook_bytes(K, D, "float32")
    assert book == 26_726_400
    assert memory.dense_feature_bytes(M, D) == 9_830_400_000
    ratio = memory.compression_ratio(M, L, K, D)
    assert ratio == pytest.approx(9_830_400_000 / 154_726_400)
    # the paper reports 148 (MiB) and 63x for this scene
    assert round((field + book) / 2**20) == 148 and int(ratio) == 63


def test_paper_scale_compact_meets_target():
    r = memory.memory_report(M, L, torch.int32, torch.float16, K, D, torch.float16, geometry_bytes=123)
    assert r["sparse_field_bytes"] == M * 5 * (4 + 2) == 96_000_000
    assert r["codebook_bytes"] == K * D * 2 == 13_363_200
    assert r["semantic_bytes"] == 109_363_200 <= 110e6
    assert r["dense_equivalent_bytes"] == M * D * 4
    assert r["compression_ratio"] == pytest.approx(M * D * 4 / 109_363_200)
    assert r["geometry_bytes"] == 123
    assert set(r) == {
        "geometry_bytes", "sparse_field_bytes", "codebook_bytes", "semantic_bytes",
        "dense_equivalent_bytes", "compression_ratio",
    }


def test_accounting_matches_real_tensors():
    m, k, d, length = 1000, 37, 64, 6
    idx = torch.zeros((m, length - 1), dtype=torch.int32)
    w = torch.zeros((m, length - 1), dtype=torch.float16)
    book = torch.zeros((k, d), dtype=torch.float16)
    assert memory.semantic_field_bytes(m, length, idx.dtype, w.dtype) == memory.tensor_bytes(idx, w)
    assert memory.codebook_bytes(k, d, book.dtype) == memory.tensor_bytes(book)
    assert memory.tensor_bytes(np.zeros((3, 4), np.float64), None) == 96


def test_dtype_names():
    assert memory.dtype_bytes("float16") == memory.dtype_bytes(torch.float16) == memory.dtype_bytes(np.float16) == 2
    assert memory.dtype_bytes("torch.int64") == 8
    assert memory.dtype_bytes("bfloat16") == 2
    with pytest.raises(ConfigError, match="dtype"):
        memory.dtype_bytes(object())


def test_empty_map_and_bad_counts():
    r = memory.memory_report(0, L, "int32", "float32", 0, D)
    assert r["semantic_bytes"] == 0 and r["compression_ratio"] == 0.0
    with pytest.raises(ConfigError, match="num_gaussians"):
        memory.semantic_field_bytes(-1, L)
    with pytest.raises(ConfigError, match="cache_length"):
        memory.semantic_field_bytes(10, 1)
    with pytest.raises(ConfigError, match="dim"):
        memory.codebook_bytes(10, 2.5)
