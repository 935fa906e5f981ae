"""Colour-only frames over the service (issue 17): the depth_source session option on gRPC and REST,
frames without depth, the reference-only ack of a stereo stream's first frame, the client's --no-depth."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import grpc
import numpy as np
import pytest
from embodiedsplat_client import encode_frame, pb

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from depth_scenes import K, TwoPlanes, pose_at  # noqa: E402

INTR = (K.fx, K.fy, K.cx, K.cy)


@pytest.fixture(scope="module")
def scene():
    return TwoPlanes(seed=5)


def wire(scene, seq, x, with_depth=False):
    rgb, depth = scene.render(pose_at(x))
    return encode_frame(seq=seq, pose=pose_at(x), intrinsics=INTR, color=rgb,
                        depth=depth.astype(np.float32) if with_depth else None)


def test_grpc_session_with_mvs_maps_colour_only_frames(client, scene):
    s = client.create_session(depth_source="mvs")
    assert s.stats()["depth_source"] == "mvs"
    acks = s.stream([wire(scene, i, 0.12 * i) for i in range(3)]).acks
    assert [a.status for a in acks] == [pb.FrameAck.STATUS_APPLIED] * 3
    assert acks[0].reference_only and acks[0].note.startswith("reference only") and acks[0].num_gaussians == 0
    assert not acks[1].reference_only and acks[1].note == "" and acks[2].num_gaussians > acks[1].num_gaussians > 1000
    info = client.stub.GetSession(pb.GetSessionRequest(session_id=s.id), metadata=client.metadata)
    assert info.depth_source == "mvs" and info.keyframes == 3


def test_rest_created_session_takes_frames_without_depth(client, scene):
    r = client.http.post("/v1/sessions", json={"depth_source": "mvs", "name": "rgb-only"})
    assert r.status_code == 201 and r.json()["depth_source"] == "mvs"
    s = client.session(r.json()["session_id"])
    acks = s.stream([wire(scene, i, 0.12 * i) for i in range(2)]).acks
    assert acks[0].reference_only and acks[1].status == pb.FrameAck.STATUS_APPLIED and acks[1].num_gaussians > 1000
    bad = client.http.post("/v1/sessions", json={"depth_source": "lidar"})
    assert bad.status_code == 422 and bad.json()["field"] == "depth_source"
    with pytest.raises(grpc.RpcError) as e:
        client.create_session(depth_source="x" * 100)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "depth_source" in e.value.details()


def test_default_session_uses_the_sensor_when_there_is_depth_and_stereo_when_not(client, scene):
    s = client.create_session()
    assert s.stats()["depth_source"] == "auto"
    first = s.add_frame(wire(scene, 0, 0.0, with_depth=True))
    assert first.status == pb.FrameAck.STATUS_APPLIED and not first.reference_only and first.num_gaussians > 1000
    second = s.add_frame(wire(scene, 1, 0.12))          # no depth: stereo against the first (a reference)
    assert second.status == pb.FrameAck.STATUS_APPLIED and not second.reference_only
    assert second.note == "" and second.num_gaussians >= first.num_gaussians   # depth found, fused with the map


def test_sensor_session_refuses_a_frame_without_depth(client, scene):
    s = client.create_session(depth_source="sensor")
    ack = s.stream([wire(scene, 0, 0.0)]).acks[0]
    assert ack.status == pb.FrameAck.STATUS_REJECTED and ack.field == "depth" and "sensor" in ack.error
    assert s.add_frame(wire(scene, 1, 0.0, with_depth=True)).status == pb.FrameAck.STATUS_APPLIED


def test_cli_stream_no_depth_sends_colour_and_poses_only(server, redkitchen_dir, capsys):
    from embodiedsplat_client.cli import main

    rc = main(["--grpc", server.grpc_target, "--http", server.http_url, "stream", str(redkitchen_dir),
               "--no-depth", "--limit", "40", "--no-progress", "--json", "--intrinsics", "525", "525", "320", "240"])
    out = capsys.readouterr().out.splitlines()
    assert rc == 0
    stats = json.loads(out[1])
    assert stats["session_id"] == out[0] and stats["depth_source"] == "mvs"
    assert stats["frames_rejected"] == 0 and stats["keyframes"] >= 2 and stats["num_gaussians"] > 0


@pytest.mark.parametrize("snapshot", [False, True])
def test_restart_restores_a_colour_only_session_with_its_depth_source(tmp_path, scene, snapshot):
    from embodiedsplat_client import Client
    from embodiedsplat_server.app import ServiceThread
    from svc_helpers import settings

    cfg = settings(tmp_path, snapshot_on_shutdown=snapshot)   # False: the log replays (session.json's option)
    with ServiceThread(cfg) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session("rgb1", depth_source="mvs")
        acks = s.stream([wire(scene, i, 0.12 * i) for i in range(2)]).acks
        before = acks[-1].num_gaussians
    assert before > 1000
    with ServiceThread(cfg) as svc, Client(svc.grpc_target, svc.http_url) as c:
        info = c.session("rgb1").stats()
        assert info["depth_source"] == "mvs" and info["num_gaussians"] == before
