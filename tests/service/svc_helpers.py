"""Helpers of the service tests: settings for loopback servers on random ports, supplied perception."""

from __future__ import annotations

import numpy as np
from embodiedsplat_client import pb
from embodiedsplat_server.settings import Settings

D = 8
SPACE = "test-basis"


def quadrant_perception(seq: int, H: int = 480, W: int = 640):
    """Synthetic supplied perception: 4 instances (image quadrants), basis features e_k rotating with seq."""
    ids = np.zeros((H, W), np.int32)
    ids[:, W // 2:] = 1
    ids[H // 2:, :] += 2
    ids[:8, :8] = -1
    feats = np.eye(D, dtype=np.float32)[[(seq // 20 + k) % D for k in range(4)]]
    return ids, feats


def with_perception(frames):
    for f in frames:
        ids, feats = quadrant_perception(f.seq)
        f.perception.CopyFrom(pb.SuppliedPerception(
            instance_ids=ids.tobytes(), features=feats.tobytes(), num_instances=4, dim=D, embedding_space=SPACE,
        ))
        yield f


def settings(tmp_path, **kw) -> Settings:
    base = dict(grpc_host="127.0.0.1", grpc_port=0, http_host="127.0.0.1", http_port=0, data_dir=tmp_path,
                perception="supplied", log_level="warning", drain_timeout_s=60)
    return Settings(**(base | kw))
