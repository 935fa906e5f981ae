"""``--perception clip`` / ``siglip`` served from the command line: ``--perception-model-path`` (or
EMBODIEDSPLAT_PERCEPTION_MODEL_PATH) reaches the backend; a missing or wrong path stops the start
with a message naming the setting. Tiny models built and saved by the test (test_perception_clip)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers")
pytest.importorskip("tokenizers")

from embodiedsplat.errors import ConfigError  # noqa: E402
from embodiedsplat_client import Client  # noqa: E402
from embodiedsplat_server.app import ServiceThread  # noqa: E402
from embodiedsplat_server.mappers import load_perception  # noqa: E402
from embodiedsplat_server.settings import Settings, parse_args  # noqa: E402
from embodiedsplat_server.warmup import synthetic_frames  # noqa: E402
from svc_helpers import settings  # noqa: E402

sys.path.insert(0, str(Path(__file__).parents[1]))
from test_perception_clip import _save_tiny  # noqa: E402


def server_exit(*args: str, tmp_path: Path) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-m", "embodiedsplat_server", "--grpc-port", "0", "--http-port", "0",
            "--data-dir", str(tmp_path / "data"), "--no-warm-up", "--log-level", "warning", *args]
    return subprocess.run(argv, capture_output=True, text=True, timeout=300, env=dict(os.environ))


def test_the_setting_comes_from_flag_and_environment(tmp_path, monkeypatch):
    assert parse_args(["--perception", "clip", "--perception-model-path", str(tmp_path)]).perception_model_path == tmp_path
    monkeypatch.setenv("EMBODIEDSPLAT_PERCEPTION_MODEL_PATH", str(tmp_path / "m"))
    assert Settings().perception_model_path == tmp_path / "m"


@pytest.mark.parametrize("family", ["clip", "siglip"])
def test_missing_or_wrong_path_is_a_start_up_error(tmp_path, family):
    with pytest.raises(ConfigError, match="perception_model_path.*--perception-model-path"):
        load_perception(family, "cpu")
    with pytest.raises(ConfigError, match=r"perception_model_path: .*nowhere.* is not a directory"):
        load_perception(family, "cpu", model_path=tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="perception_model_path: .*has no config.json"):
        load_perception(family, "cpu", model_path=tmp_path / "empty")
    with pytest.raises(ConfigError, match="perception_model_path: .*conse-dense takes no model directory"):
        load_perception("conse-dense", "cpu", model_path=tmp_path)


def test_the_server_process_refuses_to_start_without_the_model(tmp_path):
    run = server_exit("--perception", "clip", tmp_path=tmp_path)
    assert run.returncode == 2, run.stderr[-2000:]
    assert "error: perception_model_path: --perception clip needs --perception-model-path" in run.stderr
    run = server_exit("--perception", "siglip", "--perception-model-path", str(tmp_path / "nowhere"),
                      tmp_path=tmp_path)
    assert run.returncode == 2 and "nowhere" in run.stderr and "is not a directory" in run.stderr
    assert "Traceback" not in run.stderr


def test_a_tiny_clip_served_answers_text_queries(tmp_path):
    path, _, _ = _save_tiny(tmp_path, "clip")
    with ServiceThread(settings(tmp_path / "data", perception="clip", perception_model_path=path)) as svc:
        # the warm-up ran the model: frames through its image tower, queries through its text tower
        assert svc.service.warmup_report.num_gaussians > 0
        assert svc.manager.perception.space == "clip-tiny-clip"
        with Client(svc.grpc_target, svc.http_url) as c:
            s = c.create_session()
            res = s.stream(synthetic_frames(with_perception=False)[:2])
            assert not res.rejected
            info = s.stats()
            assert info["embedding_space"] == "clip-tiny-clip" and info["codebook_size"] > 0
            out = s.query(["a photo of a mug", "a chair"], top_k=5)
            assert [q["text"] for q in out["queries"]] == ["a photo of a mug", "a chair"]
            scores = [t["score"] for t in out["queries"][0]["top"]]
            assert len(scores) == 5 and scores == sorted(scores, reverse=True) and np.isfinite(scores).all()
