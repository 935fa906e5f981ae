"""Shared fixtures. Real data is reached only through EMBODIEDSPLAT_DATA (default ../shared/data)."""

from __future__ import annotations

import pytest

from embodiedsplat.datasets import default_data_root


@pytest.fixture(scope="session")
def data_root():
    root = default_data_root()
    if not root.is_dir():
        pytest.skip(f"data directory {root} is absent (set EMBODIEDSPLAT_DATA to the folder holding 7scenes-redkitchen)")
    return root


@pytest.fixture(scope="session")
def redkitchen_dir(data_root):
    path = data_root / "7scenes-redkitchen"
    if not (path / "frame-000000.color.jpg").exists():
        pytest.skip(f"7-Scenes sample {path} is absent (set EMBODIEDSPLAT_DATA)")
    return path
