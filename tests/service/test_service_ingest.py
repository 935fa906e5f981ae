"""End to end over loopback: stream real 7-Scenes frames, query, segment, export, bad input, backpressure."""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest
import torch
from embodiedsplat_client import Client, encode_frame, iter_dataset, pb
from embodiedsplat_proto import ingest_pb2_grpc as pb_grpc
from embodiedsplat_server.app import ServiceThread
from svc_helpers import SPACE, D, quadrant_perception, settings, with_perception

from embodiedsplat import MapConfig, OnlineMapper
from embodiedsplat.datasets import SevenScenesDataset

N = 60


@pytest.fixture(scope="module")
def streamed(server, redkitchen_dir):
    with Client(server.grpc_target, server.http_url) as c:
        session = c.create_session(name="kitchen")
        result = session.stream(with_perception(iter_dataset(redkitchen_dir, limit=N)), total=N)
        yield session.id, result


def test_stream_stats_match_engine(streamed, server, client, redkitchen_dir):
    sid, result = streamed
    assert [a.seq for a in result.acks] == list(range(N))
    assert not result.rejected
    stats = client.session(sid).stats()
    assert stats["frames_received"] == stats["frames_processed"] == N
    assert stats["keyframes"] == result.keyframes >= 1
    assert stats["num_gaussians"] == result.acks[-1].num_gaussians > 0
    # the same frames through the engine directly give the same map
    ds = SevenScenesDataset(redkitchen_dir)
    ref = OnlineMapper(MapConfig())
    for i in range(N):
        f = ds[i]
        ids, feats = quadrant_perception(i)
        ref.add_frame(f.with_perception(ids, feats, SPACE))
    assert stats["num_gaussians"] == len(ref)
    assert stats["codebook_size"] == ref.stats()["codebook_size"]
    g = server.manager.get(sid).mapper.gaussians()
    torch.testing.assert_close(g.means, ref.gaussians().means)


def test_query_and_segment(streamed, client):
    sid, _ = streamed
    s = client.session(sid)
    q = s.query(embedding=np.eye(D)[0].tolist(), top_k=5)
    (answer,) = q["queries"]
    assert len(answer["top"]) == 5 and answer["top"][0]["score"] >= answer["top"][-1]["score"] > 0
    assert answer["boxes"], "no region box"
    box = answer["boxes"][0]
    assert all(lo <= hi for lo, hi in zip(box["min"], box["max"], strict=True))
    two = s.query(embedding=np.eye(D)[:2].tolist(), top_k=1)
    assert len(two["queries"]) == 2
    # the entry index built for these queries is reported with the session (offsets: 8 bytes per entry,
    # then 4 bytes per live slot)
    stats = s.stats()
    assert stats["query_cache_bytes"] > 8 * (stats["codebook_size"] + 1), stats["query_cache_bytes"]
    r = client.http.post(f"/v1/sessions/{sid}/segment", json={"embeddings": np.eye(D)[:4].tolist(), "labels": True})
    assert r.status_code == 200, r.text
    seg = r.json()
    M = seg["num_gaussians"]
    assert sum(seg["counts"].values()) + seg["unlabelled"] == M
    assert len(seg["labels"]) == M and set(seg["labels"]) <= {-1, 0, 1, 2, 3}
    packed = client.http.post(f"/v1/sessions/{sid}/segment", json={"embeddings": np.eye(D)[:4].tolist(),
                                                                  "labels": True},
                              headers={"Accept": "application/vnd.msgpack"})
    assert packed.headers["content-type"].startswith("application/vnd.msgpack")
    import msgpack

    assert np.frombuffer(msgpack.unpackb(packed.content)["labels"], "<i4").tolist() == seg["labels"]
    # a vector of the wrong dimension: a 409 problem with the shape that was sent
    r = client.http.post(f"/v1/sessions/{sid}/query", json={"embedding": [1.0] * (D + 1)})
    assert r.status_code == 409 and f"got shape ({D + 1},)" in r.json()["detail"], r.text
    # no text encoder on this server: a text query is a clear 409 problem
    r = client.http.post(f"/v1/sessions/{sid}/query", json={"text": "a mug"})
    assert r.status_code == 409 and r.headers["content-type"] == "application/problem+json"


def test_export_ply_parses_with_plyfile(streamed, server, client, tmp_path):
    plyfile = pytest.importorskip("plyfile")
    sid, _ = streamed
    path = client.session(sid).export(tmp_path / "map.ply")
    v = plyfile.PlyData.read(str(path))["vertex"]
    g = server.manager.get(sid).mapper.gaussians()
    assert v.count == len(g)
    names = v.data.dtype.names
    inria = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert list(names) == inria  # the plain INRIA layout by default; the semantic extras on request
    extra = plyfile.PlyData.read(str(client.session(sid).export(tmp_path / "sem.ply", semantics=True)))["vertex"]
    assert list(extra.data.dtype.names[:17]) == inria and "sem_idx_0" in extra.data.dtype.names
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), g.means.numpy(), rtol=0, atol=0)
    np.testing.assert_allclose(1 / (1 + np.exp(-v["opacity"])), g.opacities.numpy(), atol=1e-5)
    np.testing.assert_allclose(np.exp(v["scale_0"]), g.scales[:, 0].numpy(), rtol=1e-5)
    np.testing.assert_allclose(v["f_dc_0"] * 0.28209479177387814 + 0.5, g.colors[:, 0].numpy(), atol=1e-5)
    gsply = pytest.importorskip("gsply")  # an independent 3DGS reader of both variants
    for ply in (path, tmp_path / "sem.ply"):
        d = gsply.plyread(str(ply))
        np.testing.assert_array_equal(d.means, g.means.numpy())
        np.testing.assert_array_equal(d.quats, g.quats.numpy())
        np.testing.assert_allclose(1 / (1 + np.exp(-d.opacities)), g.opacities.numpy(), atol=1e-5)
    r = client.http.get(f"/v1/sessions/{sid}/export", headers={"Range": "bytes=0-2"})
    assert r.status_code == 206 and r.content == b"ply"
    z = client.http.get(f"/v1/sessions/{sid}/export", params={"format": "zip"})
    import io
    import zipfile

    names = zipfile.ZipFile(io.BytesIO(z.content)).namelist()
    assert {"point_cloud.ply", "codebook.npy", "meta.json"} <= set(names)


def _small_frame(seq, bad=None):
    rgb = np.full((16, 16, 3), 128, np.uint8)
    depth = np.full((16, 16), 1500, np.uint16)
    pose = np.eye(4)
    ids = np.zeros((16, 16), np.int32)
    if bad == "depth_size":
        depth = depth[:8]
    if bad == "nan_pose":
        pose = pose.copy()
        pose[0, 3] = np.nan
    msg = encode_frame(seq=seq, pose=pose, intrinsics=(20.0, 20.0, 8.0, 8.0), color=rgb, depth=depth,
                       instance_ids=ids, instance_features=np.eye(D, dtype=np.float32)[:1], embedding_space=SPACE)
    if bad == "truncated_jpeg":
        from io import BytesIO

        from PIL import Image

        buf = BytesIO()
        Image.fromarray(rgb).save(buf, format="JPEG")
        msg.color.CopyFrom(pb.ColorImage(encoding=pb.ColorImage.ENCODING_JPEG, data=buf.getvalue()[:200]))
    return msg


def _moved(msg: pb.Frame, dx: float) -> None:
    """Shift a wire frame's camera by ``dx`` metres along x (far enough: the keyframe test takes it)."""
    pose = list(msg.pose)
    pose[3] += dx
    del msg.pose[:]
    msg.pose.extend(pose)


def test_bad_frames_are_rejected_and_session_goes_on(client, redkitchen_dir):
    s = client.create_session()
    real = list(with_perception(iter_dataset(redkitchen_dir, limit=2)))
    frames = [real[0]]
    for i, kind in enumerate(["truncated_jpeg", "depth_size", "nan_pose"], start=1):
        bad = pb.Frame()
        bad.CopyFrom(real[1])
        bad.seq = i
        _moved(bad, 1.0)   # a keyframe: decoded (a frame the keyframe test skips is never decoded)
        if kind == "truncated_jpeg":
            bad.color.data = bad.color.data[: len(bad.color.data) // 3]
        elif kind == "depth_size":
            small = _small_frame(0)
            bad.depth.CopyFrom(small.depth)
        else:
            pose = list(bad.pose)
            pose[3] = float("nan")
            del bad.pose[:]
            bad.pose.extend(pose)
        frames.append(bad)
    real[1].seq = 4
    frames.append(real[1])
    result = s.stream(frames)
    status = [a.status for a in result.acks]
    assert [a.seq for a in result.acks] == [0, 1, 2, 3, 4]
    assert status[1:4] == [pb.FrameAck.STATUS_REJECTED] * 3
    assert all(a.code == grpc.StatusCode.INVALID_ARGUMENT.value[0] for a in result.rejected)
    assert [a.field for a in result.rejected] == ["color.data", "depth", "pose"]
    assert status[0] == pb.FrameAck.STATUS_APPLIED and status[4] in (pb.FrameAck.STATUS_APPLIED, pb.FrameAck.STATUS_SKIPPED)
    info = s.stats()
    assert info["frames_processed"] == 5 and info["frames_rejected"] == 3 and "pose" in info["last_error"]
    # unary: a bad frame fails the call with INVALID_ARGUMENT, the next one is accepted
    with pytest.raises(grpc.RpcError) as e:
        s.add_frame(_small_frame(10, bad="nan_pose"))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "pose" in e.value.details()
    # repeated sequence number
    with pytest.raises(grpc.RpcError) as e:
        s.add_frame(_small_frame(10))
    assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert s.add_frame(_small_frame(11)).status != pb.FrameAck.STATUS_REJECTED


def test_unknown_session_is_not_found(client):
    for call in (lambda: client.session("nope").info(),
                 lambda: client.session("nope").stream([_small_frame(0)])):
        with pytest.raises(grpc.RpcError) as e:
            call()
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
    r = client.http.get("/v1/sessions/nope")
    assert r.status_code == 404 and r.json()["status"] == 404


def test_disconnect_mid_stream_leaves_session_consistent(client, redkitchen_dir):
    s = client.create_session()
    frames = list(with_perception(iter_dataset(redkitchen_dir, limit=12)))
    stub = pb_grpc.IngestStub(grpc.insecure_channel(client.grpc_target))

    def gen():
        for f in frames:
            f.session_id = s.id
            yield f

    call = stub.StreamFrames(gen())
    got = [next(call) for _ in range(3)]
    call.cancel()
    assert [a.seq for a in got] == [0, 1, 2]
    for _ in range(200):  # the frames already accepted are still processed
        info = s.info()
        if info.queue_depth == 0 and info.frames_processed == info.frames_received:
            break
        time.sleep(0.05)
    assert info.frames_processed == info.frames_received >= 3
    last = info.last_seq
    rest = s.stream([f for f in frames if f.seq > last])
    assert [a.seq for a in rest.acks] == list(range(last + 1, 12))
    assert s.info().frames_processed == 12


def test_queries_are_answered_during_ingest(client, redkitchen_dir):
    s = client.create_session()
    first = list(with_perception(iter_dataset(redkitchen_dir, limit=20)))
    s.stream(first[:1])
    done = threading.Event()
    out = {}

    def ingest():
        out["result"] = s.stream(first[1:])
        done.set()

    t = threading.Thread(target=ingest)
    t.start()
    answered = 0
    while not done.is_set() or answered == 0:
        r = s.query(embedding=np.eye(D)[1].tolist(), top_k=3)
        assert r["num_gaussians"] > 0
        answered += 1
    t.join()
    assert len(out["result"].acks) == 19 and answered >= 1


class SlowMapper:
    """Engine stand-in that takes 30 ms per frame (to fill the queue)."""

    def __init__(self):
        self.n = 0

    def add_frame(self, frame):
        time.sleep(0.03)
        self.n += 1
        return type("R", (), {"keyframe": True, "timings_ms": {"total": 30.0}})()

    def stats(self):
        return {"num_gaussians": self.n, "codebook_size": 0}

    def state_dict(self):
        return {"n": torch.tensor(self.n)}


class SlowFactory:
    def __call__(self):
        return SlowMapper()

    def from_state(self, state):
        m = SlowMapper()
        m.n = int(state["n"])
        return m


def test_full_queue_stalls_sender_and_drops_nothing(tmp_path):
    st = settings(tmp_path, queue_size=2, restore=False, snapshot_on_shutdown=False)
    with ServiceThread(st, mapper_factory=SlowFactory()) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session()
        session = svc.manager.get(s.id)
        backlog, stop = [], threading.Event()

        def watch():
            while not stop.is_set():
                backlog.append(session.counters.frames_received - session.counters.frames_processed)
                time.sleep(0.002)

        w = threading.Thread(target=watch)
        w.start()
        n = 25
        result = s.stream([_small_frame(i) for i in range(n)], max_in_flight=1000)
        stop.set()
        w.join()
        assert [a.seq for a in result.acks] == list(range(n))
        assert session.counters.frames_processed == n and session.mapper.n == n
        # never more than queue_size frames read off the wire ahead of the worker
        assert max(backlog) <= st.queue_size
        assert max(a.queue_depth for a in result.acks) <= st.queue_size
