"""What third-party gRPC clients rely on (issue 13): server reflection v1 (and v1alpha), google.rpc error
details naming the field and its value, and a SessionInfo with the state as an enum and the memory
figures REST shows."""

from __future__ import annotations

import grpc
import httpx
import numpy as np
import pytest
from embodiedsplat_client import Client, field_violations, pb
from embodiedsplat_client.wire import encode_instance_ids
from embodiedsplat_server.app import ServiceThread
from google.protobuf import descriptor_pb2
from google.rpc import error_details_pb2
from grpc_reflection.v1alpha import reflection_pb2
from grpc_status import rpc_status
from svc_helpers import settings, small_frame


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    st = settings(tmp_path_factory.mktemp("api"), session_memory_mb=512)
    with ServiceThread(st) as svc:
        yield svc


@pytest.fixture()
def client(server):
    with Client(server.grpc_target, server.http_url) as c:
        yield c


def reflect(channel, version: str, request: reflection_pb2.ServerReflectionRequest):
    """One request on ``grpc.reflection.<version>`` (v1 and v1alpha share the messages' wire form)."""
    call = channel.stream_stream(f"/grpc.reflection.{version}.ServerReflection/ServerReflectionInfo",
                                 request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
                                 response_deserializer=reflection_pb2.ServerReflectionResponse.FromString)
    (answer,) = list(call(iter([request]), timeout=10))
    return answer


@pytest.mark.parametrize("version", ["v1", "v1alpha"])
def test_reflection_lists_and_describes_every_service(server, version):
    with grpc.insecure_channel(server.grpc_target) as ch:
        listed = reflect(ch, version, reflection_pb2.ServerReflectionRequest(list_services=""))
        names = {s.name for s in listed.list_services_response.service}
        assert {"embodiedsplat.v1.Ingest", "grpc.health.v1.Health", "grpc.reflection.v1.ServerReflection",
                "grpc.reflection.v1alpha.ServerReflection"} <= names, names
        for name in names:   # what `grpcurl describe` does for each listed service
            got = reflect(ch, version, reflection_pb2.ServerReflectionRequest(file_containing_symbol=name))
            assert got.WhichOneof("message_response") == "file_descriptor_response", (name, got)
            files = [descriptor_pb2.FileDescriptorProto.FromString(b)
                     for b in got.file_descriptor_response.file_descriptor_proto]
            assert any(name.rsplit(".", 1)[1] in {s.name for s in f.service} and name.startswith(f.package)
                       for f in files), name
        got = reflect(ch, version, reflection_pb2.ServerReflectionRequest(file_containing_symbol="embodiedsplat.v1.Ingest"))
        fd = descriptor_pb2.FileDescriptorProto.FromString(got.file_descriptor_response.file_descriptor_proto[0])
        assert fd.name == "embodiedsplat/v1/ingest.proto" and fd.options.java_package and fd.options.go_package
        status = next(e for m in fd.message_type if m.name == "FrameAck" for e in m.enum_type)
        assert [v.name for v in status.value] == ["STATUS_UNSPECIFIED", "STATUS_APPLIED", "STATUS_SKIPPED",
                                                  "STATUS_REJECTED"]
        missing = reflect(ch, version, reflection_pb2.ServerReflectionRequest(file_containing_symbol="no.Such"))
        assert missing.error_response.error_code == grpc.StatusCode.NOT_FOUND.value[0]


def _details(exc: grpc.RpcError) -> list:
    return list(rpc_status.from_call(exc).details)


@pytest.mark.parametrize(("edit", "field", "value"), [
    (lambda f: setattr(f.intrinsics, "fx", 1e-300), "intrinsics.fx", "1e-300"),
    (lambda f: f.pose.__setitem__(3, 1e308), "pose", "1e+308"),
    (lambda f: setattr(f.depth, "scale", 1e9), "depth.scale", "1000000000"),
    (lambda f: setattr(f, "timestamp_s", float("nan")), "timestamp_s", "nan"),
    (lambda f: f.perception.MergeFrom(pb.SuppliedPerception(   # the 0.1 wire: raw int32
        instance_ids=np.full((16, 16), 7, np.int32).tobytes(),
        instance_ids_encoding=pb.SuppliedPerception.INSTANCE_IDS_ENCODING_RAW_I32)), "perception.instance_ids",
     "values span [7, 7]"),
    (lambda f: setattr(f.perception, "instance_ids", encode_instance_ids(np.full((16, 16), 7))[0]),   # a PNG
     "perception.instance_ids", "holds id 7 (instance_ids_encoding_png)"),
])
def test_a_bad_frame_fails_with_a_field_violation_naming_field_and_value(client, edit, field, value):
    s = client.create_session()
    f = small_frame(0)
    edit(f)
    with pytest.raises(grpc.RpcError) as e:
        s.add_frame(f)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    (got_field, description), = field_violations(e.value)
    assert got_field == field and value in description.lower(), description
    assert rpc_status.from_call(e.value).message == e.value.details()
    assert s.add_frame(small_frame(1)).status == pb.FrameAck.STATUS_APPLIED   # the session goes on


def test_undecodable_image_bytes_are_described_without_a_python_repr(client):
    s = client.create_session()
    f = small_frame(0)
    f.color.CopyFrom(pb.ColorImage(encoding=pb.ColorImage.ENCODING_JPEG, data=b"\x01\x02not an image at all"))
    with pytest.raises(grpc.RpcError) as e:
        s.add_frame(f)
    (field, description), = field_violations(e.value)
    assert field == "color.data" and "0x" not in description and "BytesIO" not in description, description
    assert "01 02 6e 6f" in description and "not a JPEG or PNG image" in description
    f.seq = 2
    f.pose[3] = 1.0    # 1 m from frame 1: a keyframe, so it is decoded (a frame the keyframe test skips is not)
    ack = s.stream([small_frame(1), f]).acks[1]            # the stream's ack says the same, without repr
    assert ack.status == pb.FrameAck.STATUS_REJECTED and "BytesIO" not in ack.error and ack.field == "color.data"


def test_a_bad_session_id_names_the_field(client):
    with pytest.raises(grpc.RpcError) as e:
        client.stub.CreateSession(pb.CreateSessionRequest(session_id="abc\n"))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert [f for f, _ in field_violations(e.value)] == ["session_id"]


def test_a_quota_failure_names_the_setting(tmp_path):
    st = settings(tmp_path, api_keys=["k1"], mapper="noop", max_sessions_per_key=1)
    with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url, api_key="k1") as c:
        c.create_session()
        with pytest.raises(grpc.RpcError) as e:
            c.create_session()
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and field_violations(e.value) == []
    (detail,) = _details(e.value)
    q = error_details_pb2.QuotaFailure()
    assert detail.Unpack(q) and q.violations[0].subject == "max_sessions_per_key"
    assert q.violations[0].description.startswith("max_sessions_per_key = 1")


def test_errors_without_a_field_carry_no_details(client):
    with pytest.raises(grpc.RpcError) as e:
        client.stub.GetSession(pb.GetSessionRequest(session_id="nobody"))
    assert e.value.code() == grpc.StatusCode.NOT_FOUND and field_violations(e.value) == []


def test_session_info_has_the_state_enum_and_the_rest_figures(server, client):
    s = client.create_session(name="figures")
    for seq in range(3):
        s.add_frame(small_frame(seq, feature=seq))
    bad = small_frame(5)
    bad.intrinsics.fx = 1e-300
    assert s.stream([bad]).acks[0].status == pb.FrameAck.STATUS_REJECTED
    info = s.info()
    rest = httpx.get(f"{server.http_url}/v1/sessions/{s.id}").json()
    assert info.session_state == pb.SESSION_STATE_OPEN and info.state == "open"
    assert info.frames_rejected == rest["frames_rejected"] == 1
    assert (info.memory_bytes, info.semantic_memory_bytes, info.memory_cap_bytes, info.memory_capped) == \
        (rest["memory_bytes"], rest["semantic_memory_bytes"], rest["memory_cap_bytes"], rest["memory_capped"])
    assert info.memory_bytes > info.semantic_memory_bytes > 0 and info.memory_cap_bytes == 512 << 20
    assert info.created_unix_s == pytest.approx(rest["created"]) and info.created_unix_s > 1.7e9
    closed = s.close()
    assert closed.session_state == pb.SESSION_STATE_CLOSED and closed.state == "closed"
