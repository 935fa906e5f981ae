"""bench/gpu_check.py runs on a machine without CUDA: CPU parts at a small scale, CUDA parts skipped
with their reason, one JSON (the script is meant to be run once, unchanged, on a GPU box)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "gpu_check.py"


@pytest.mark.slow
@pytest.mark.skipif(torch.cuda.is_available(), reason="on a CUDA machine run bench/gpu_check.py itself")
def test_gpu_check_runs_on_cpu_and_says_what_it_skipped(tmp_path, monkeypatch):
    monkeypatch.setenv("EMBODIEDSPLAT_DATA", str(tmp_path / "no-data"))    # the synthetic-room fallback
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "gpu.json"
    res = mod.main(["--frames", "6", "--M", "20000", "--repeats", "1", "--json", str(out)])
    assert json.loads(out.read_text())["cuda_available"] is False
    assert "no CUDA device" in res["note"]
    for key in ("fusion_cuda", "cpu_vs_cuda_map", "cuda_tests"):
        assert res[key].startswith("skipped: no CUDA device")
    assert res["frames_source"].startswith("synthetic room")
    assert res["fusion_cpu"]["gaussians"] > 0 and res["fusion_cpu"]["keyframes"] >= 2
    q = res["query"]
    assert q["M"] == 20_000 and all(q[k] > 0 for k in ("kernel_ms", "api_ms", "api_topk_ms", "classify20_ms",
                                                        "dense_omd_ms", "api_ms_compact"))
    assert res["render"]["ms_100k_numba"] > 0 and res["render"]["heatmap_ms_100k_numba"] > 0
