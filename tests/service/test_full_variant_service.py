"""Full-variant sessions over REST: the session option at creation and the features field of query / segment."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
import torch
from embodiedsplat_client import Client
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.mappers import EngineMapperFactory
from svc_helpers import D, SPACE, settings, small_frame

from embodiedsplat.full.model import Geometry3DModel, ModelSpec, save_checkpoint


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("full")
    torch.manual_seed(0)
    ck = tmp / "tiny.pt"
    save_checkpoint(Geometry3DModel(ModelSpec(text_dim=D, latent_dim=8, out_dim=16, channels=(8, 8, 16), voxel_size=0.1,
                                              decoder_hidden=16)), ck, [SPACE])
    factory = EngineMapperFactory(config={"full_checkpoint": str(ck), "keyframe_distance": 1e-6})
    with ServiceThread(settings(tmp / "svc"), mapper_factory=factory) as svc:
        yield svc


def test_full_session_answers_2d_3d_and_ensemble(service):
    url = service.http_url
    r = httpx.post(f"{url}/v1/sessions", json={"session_id": "full1", "variant": "full"})
    assert r.status_code in (200, 201), r.text
    r = httpx.post(f"{url}/v1/sessions", json={"session_id": "fast1"})
    assert r.status_code in (200, 201), r.text
    with Client(service.grpc_target, url) as c:
        for sid in ("full1", "fast1"):
            s = c.session(sid)
            for i in range(3):
                pose = np.eye(4)
                pose[0, 3] = 0.05 * i
                s.add_frame(small_frame(i, pose, feature=i))
            s.resume_point()
    m = service.manager.get("full1").mapper
    assert m.config.variant == "full" and len(m.field_3d) == len(m)
    emb = np.eye(D)[1].tolist()
    tops = {}
    for feat in ("2d", "3d", "ensemble"):
        r = httpx.post(f"{url}/v1/sessions/full1/query", json={"embedding": emb, "top_k": 5, "boxes": 0, "features": feat})
        assert r.status_code == 200, r.text
        tops[feat] = r.json()["queries"][0]["top"]
        assert len(tops[feat]) == 5
    expect = m.query(torch.tensor(emb, dtype=torch.float32), features="3d")
    best = torch.topk(expect, 5).values
    np.testing.assert_allclose([t["score"] for t in tops["3d"]], best.numpy(), rtol=1e-5, atol=1e-6)
    r = httpx.post(f"{url}/v1/sessions/full1/segment", json={"embeddings": np.eye(D)[:3].tolist(), "features": "ensemble",
                                                            "labels": True})
    assert r.status_code == 200, r.text
    labels = m.classify(torch.eye(D)[:3], features="ensemble")[0]
    assert r.json()["labels"] == labels.tolist()
    # a fast session refuses 3d features; an unknown value is a 422
    r = httpx.post(f"{url}/v1/sessions/fast1/query", json={"embedding": emb, "features": "3d"})
    assert r.status_code == 409 and "variant" in r.json()["detail"]
    r = httpx.post(f"{url}/v1/sessions/full1/segment", json={"embeddings": [emb], "features": "4d"})
    assert r.status_code == 422
    r = httpx.post(f"{url}/v1/sessions", json={"variant": "huge"})
    assert r.status_code == 422
