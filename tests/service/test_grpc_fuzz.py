"""gRPC fuzz (issue 12): random and mutated ``Frame`` messages, and raw byte mutations of a serialised
valid frame, through StreamFrames and AddFrame of an in-process server. Every ack is APPLIED / SKIPPED /
REJECTED with a code of the table in docs/service.md, a call never ends INTERNAL / UNKNOWN, and the
session still answers REST afterwards. Seeded (derandomize) and bounded, so CI sees the same cases."""

from __future__ import annotations

import math
import os
from collections import Counter

import grpc
import numpy as np
import pytest
from embodiedsplat_client import pb
from embodiedsplat_server.grpc_service import SERVICE_NAME
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from svc_helpers import D, small_frame

# docs/service.md, "situation | outcome": an ack's code, and the codes a call / stream may end with
ACK_CODES = {grpc.StatusCode.INVALID_ARGUMENT.value[0], grpc.StatusCode.RESOURCE_EXHAUSTED.value[0]}
CALL_CODES = {grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.NOT_FOUND,
              grpc.StatusCode.RESOURCE_EXHAUSTED}
FUZZ = settings(derandomize=True, max_examples=int(os.environ.get("GRPC_FUZZ_EXAMPLES", "100")), deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
STREAM = f"/{SERVICE_NAME}/StreamFrames"
ADD = f"/{SERVICE_NAME}/AddFrame"

odd_floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1e-300, 0.0, -0.0, 3.5e38, 1e5, 1e-6]),
)
int32s = st.one_of(st.sampled_from([0, -1, 1, 15, 16, 17, 2**31 - 1, -2**31, 20000]),
                   st.integers(-2**31, 2**31 - 1))
blobs = st.binary(max_size=64)
SEEN: Counter = Counter()   # outcomes over the module, so a fuzz that never reaches a branch fails


def _cut(data: bytes, k: int) -> bytes:
    return data[:k % (len(data) + 1)]


def _f32(values) -> bytes:
    with np.errstate(over="ignore"):   # 1e308 -> inf on purpose
        return np.asarray(values, np.float64).astype(np.float32).tobytes()


def _set_pose(f, i, v):
    p = list(f.pose)
    if i >= len(p):   # an earlier mutation shortened the pose
        return
    p[i] = v
    del f.pose[:]
    f.pose.extend(p)


def _set_pose_list(f, vals):
    del f.pose[:]
    f.pose.extend(vals)


# each mutation: (a name for the failure report, a function mutating a pb.Frame in place)
mutations = st.one_of(
    st.tuples(st.integers(0, 15), odd_floats).map(lambda a: ("pose[i]", lambda f: _set_pose(f, *a))),
    st.lists(odd_floats, max_size=20).map(lambda v: ("pose", lambda f: _set_pose_list(f, v))),
    st.tuples(st.sampled_from(["fx", "fy", "cx", "cy"]), odd_floats).map(
        lambda a: ("intrinsics", lambda f: setattr(f.intrinsics, *a))),
    st.tuples(st.sampled_from(["color", "depth"]), st.sampled_from(["width", "height"]), int32s).map(
        lambda a: ("size", lambda f: setattr(getattr(f, a[0]), a[1], a[2]))),
    st.tuples(st.sampled_from(["color", "depth"]), st.integers(0, 6)).map(
        lambda a: ("encoding", lambda f: setattr(getattr(f, a[0]), "encoding", a[1]))),
    st.tuples(st.sampled_from(["color", "depth"]), st.integers(0, 4096)).map(
        lambda a: ("truncated", lambda f: setattr(getattr(f, a[0]), "data", _cut(getattr(f, a[0]).data, a[1])))),
    st.tuples(st.sampled_from(["color", "depth"]), blobs).map(
        lambda a: ("garbage", lambda f: setattr(getattr(f, a[0]), "data", a[1]))),
    st.tuples(st.sampled_from(["color", "depth"]), st.integers(0, 4096), blobs).map(
        lambda a: ("spliced", lambda f: setattr(getattr(f, a[0]), "data",
                                                 _cut(getattr(f, a[0]).data, a[1]) + a[2]))),
    odd_floats.map(lambda v: ("depth.scale", lambda f: setattr(f.depth, "scale", v))),
    st.tuples(st.sampled_from(["num_instances", "dim"]), int32s).map(
        lambda a: ("perception", lambda f: setattr(f.perception, *a))),
    st.tuples(st.sampled_from(["instance_ids", "features"]), st.integers(0, 2048)).map(
        lambda a: ("perception bytes", lambda f: setattr(f.perception, a[0], _cut(getattr(f.perception, a[0]), a[1])))),
    st.tuples(st.sampled_from(["instance_ids", "features"]), blobs).map(
        lambda a: ("perception garbage", lambda f: setattr(f.perception, *a))),
    st.integers(-4, 4).map(lambda n: ("instance ids", lambda f: f.perception.MergeFrom(pb.SuppliedPerception(
        instance_ids=np.full((16, 16), n, np.int32).tobytes(),
        instance_ids_encoding=pb.SuppliedPerception.INSTANCE_IDS_ENCODING_RAW_I32)))),
    st.tuples(st.sampled_from(["instance_ids_encoding", "features_encoding"]), st.integers(0, 6)).map(
        lambda a: ("perception encoding", lambda f: setattr(f.perception, *a))),
    st.lists(odd_floats, max_size=3 * D).map(lambda v: ("features", lambda f: setattr(
        f.perception, "features", _f32(v)))),
    st.text(max_size=20).map(lambda s: ("embedding_space", lambda f: setattr(f.perception, "embedding_space", s))),
    st.text(max_size=70).map(lambda s: ("session_id", lambda f: setattr(f, "session_id", s))),
    st.one_of(st.sampled_from([0, -1, 1, 2**63 - 1, -2**63]), st.integers(-2**63, 2**63 - 1)).map(
        lambda s: ("seq", lambda f: setattr(f, "seq", s))),
    odd_floats.map(lambda v: ("timestamp_s", lambda f: setattr(f, "timestamp_s", v))),
    st.sampled_from(["color", "depth", "perception", "intrinsics"]).map(
        lambda n: ("cleared", lambda f: f.ClearField(n))),
)


@st.composite
def byte_mutations(draw, data: bytes) -> bytes:
    """A serialised valid frame with a few bytes flipped, cut, inserted or removed."""
    b = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "cut", "insert", "delete"]))
        i = draw(st.integers(0, max(len(b) - 1, 0)))
        if kind == "flip" and b:
            b[i] ^= draw(st.integers(1, 255))
        elif kind == "cut":
            del b[i:]
        elif kind == "insert":
            b[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif b:
            del b[i:i + draw(st.integers(1, 8))]
    return bytes(b)


@pytest.fixture(scope="module")
def channel(server):
    with grpc.insecure_channel(server.grpc_target) as ch:
        yield ch


def valid(sid: str, seq: int) -> pb.Frame:
    f = small_frame(seq)
    f.session_id = sid
    return f


def check_ack(ack: pb.FrameAck, note: str) -> None:
    assert ack.status in (pb.FrameAck.STATUS_APPLIED, pb.FrameAck.STATUS_SKIPPED, pb.FrameAck.STATUS_REJECTED), (note, ack)
    SEEN[pb.FrameAck.Status.Name(ack.status)] += 1
    if ack.status == pb.FrameAck.STATUS_REJECTED:
        assert ack.code in ACK_CODES and ack.error, (note, ack)
    else:
        assert ack.code == 0, (note, ack)


def stream_raw(channel, payloads: list[bytes], note: str) -> list[pb.FrameAck]:
    """StreamFrames with raw request bytes; the acks before the stream ended (with a documented code)."""
    call = channel.stream_stream(STREAM, request_serializer=lambda b: b, response_deserializer=pb.FrameAck.FromString)
    acks = []
    try:
        for ack in call(iter(payloads), timeout=60):
            check_ack(ack, note)
            acks.append(ack)
    except grpc.RpcError as e:
        assert e.code() in CALL_CODES, (note, e.code(), e.details())
        SEEN[f"stream {e.code().name}"] += 1
    return acks


def add_raw(channel, payload: bytes, note: str) -> None:
    call = channel.unary_unary(ADD, request_serializer=lambda b: b, response_deserializer=pb.FrameAck.FromString)
    try:
        ack = call(payload, timeout=60)
    except grpc.RpcError as e:
        assert e.code() in CALL_CODES, (note, e.code(), e.details())
    else:
        check_ack(ack, note)
        assert ack.status != pb.FrameAck.STATUS_REJECTED, (note, ack)   # a rejection fails the unary call


def answers(client, sid: str, note: str, server=None) -> None:
    """The session is listed, answers a query with a finite top list, and its map is finite."""
    g = client.http.get(f"/v1/sessions/{sid}")
    assert g.status_code == 200, (note, g.text)
    q = client.http.post(f"/v1/sessions/{sid}/query", json={"embedding": np.eye(D)[0].tolist(), "top_k": 3})
    assert q.status_code == 200, (note, q.text)
    top = q.json()["queries"][0]["top"]
    assert top and all(np.isfinite(t["score"]) for t in top), (note, top)
    if server is not None:
        means = server.manager.get(sid).mapper.gaussians().means.numpy()
        assert np.isfinite(means).all() and np.abs(means).max() < 1e4, note


def fresh(client, channel) -> str:
    """A session holding one applied frame (seq 0)."""
    sid = client.create_session().id
    (ack,) = stream_raw(channel, [valid(sid, 0).SerializeToString()], "seed frame")
    assert ack.status == pb.FrameAck.STATUS_APPLIED
    return sid


@FUZZ
@given(muts=st.lists(mutations, min_size=1, max_size=3))
def test_mutated_frames_get_documented_acks_and_the_session_goes_on(server, client, channel, muts):
    note = [m[0] for m in muts]
    sid = fresh(client, channel)
    try:
        f = valid(sid, 1)
        for _, mutate in muts:
            mutate(f)
        raw = f.SerializeToString()
        stream_raw(channel, [raw, valid(sid, 10**6).SerializeToString()], f"stream {note}")
        add_raw(channel, raw, f"add {note}")
        answers(client, sid, note, server)
        # and it goes on mapping: a later valid frame is not rejected
        last = client.http.get(f"/v1/sessions/{sid}").json()["last_seq"]
        if last < 2**63 - 1:
            (ack,) = stream_raw(channel, [valid(sid, last + 1).SerializeToString()], f"after {note}")
            assert ack.status != pb.FrameAck.STATUS_REJECTED, (note, ack)
    finally:
        assert client.http.delete(f"/v1/sessions/{sid}").status_code == 204


@FUZZ
@given(data=st.data())
def test_byte_mutated_frames_get_documented_outcomes(server, client, channel, data):
    sid = fresh(client, channel)
    try:
        raw = data.draw(byte_mutations(valid(sid, 1).SerializeToString()))
        stream_raw(channel, [raw, valid(sid, 10**6).SerializeToString()], "stream bytes")
        add_raw(channel, raw, "add bytes")
        answers(client, sid, "bytes", server)
    finally:
        assert client.http.delete(f"/v1/sessions/{sid}").status_code == 204


@settings(derandomize=True, max_examples=30, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw=st.binary(max_size=256))
def test_random_bytes_and_random_frames_never_internal(client, channel, raw):
    sid = fresh(client, channel)
    try:
        stream_raw(channel, [raw], "random bytes as first message")
        stream_raw(channel, [valid(sid, 5).SerializeToString(), raw], "random bytes after a valid frame")
        add_raw(channel, raw, "random bytes")
        answers(client, sid, "random bytes")
    finally:
        assert client.http.delete(f"/v1/sessions/{sid}").status_code == 204


def test_the_fuzz_reached_rejections_applied_frames_and_ended_streams():
    """Run after the fuzz tests above (file order): the cases reached every kind of outcome."""
    if not SEEN:
        pytest.skip("run with the fuzz tests of this module")
    assert SEEN["STATUS_REJECTED"] > 10 and SEEN["STATUS_APPLIED"] + SEEN["STATUS_SKIPPED"] > 10, SEEN
    assert SEEN["stream INVALID_ARGUMENT"] > 0 and SEEN["stream FAILED_PRECONDITION"] > 0, SEEN
