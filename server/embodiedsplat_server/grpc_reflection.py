"""gRPC server reflection under both names clients ask for: ``grpc.reflection.v1`` and ``v1alpha``.

grpcio-reflection (1.85) serves only ``grpc.reflection.v1alpha.ServerReflection``; current grpcurl,
Postman and grpc-js tools ask ``grpc.reflection.v1`` first. The two protocols are the same messages
under another package name (identical field numbers), so v1 is the v1alpha servicer behind a second
method path. v1's own descriptor (the v1alpha file under the v1 package) goes into the default pool,
so that ``describe grpc.reflection.v1.ServerReflection`` answers like every other listed service.
"""

from __future__ import annotations

import grpc
from google.protobuf import descriptor_pb2, descriptor_pool
from grpc_reflection.v1alpha import reflection, reflection_pb2, reflection_pb2_grpc

V1_SERVICE = "grpc.reflection.v1.ServerReflection"
_V1_FILE = "grpc/reflection/v1/reflection.proto"


def _register_v1_descriptor(pool: descriptor_pool.DescriptorPool) -> None:
    try:
        pool.FindFileByName(_V1_FILE)
        return
    except KeyError:
        pass
    fd = descriptor_pb2.FileDescriptorProto()
    reflection_pb2.DESCRIPTOR.CopyToProto(fd)
    old = fd.package
    fd.name, fd.package = _V1_FILE, "grpc.reflection.v1"
    for message in fd.message_type:     # type references are fully qualified: ".grpc.reflection.v1alpha.X"
        for field in message.field:
            if field.type_name.startswith(f".{old}."):
                field.type_name = ".grpc.reflection.v1." + field.type_name[len(old) + 2:]
    for service in fd.service:
        for method in service.method:
            method.input_type = ".grpc.reflection.v1." + method.input_type[len(old) + 2:]
            method.output_type = ".grpc.reflection.v1." + method.output_type[len(old) + 2:]
    fd.options.Clear()
    pool.Add(fd)


def enable_reflection(service_names: tuple[str, ...], server) -> None:
    """Serve reflection v1 and v1alpha on ``server`` for ``service_names`` (and themselves)."""
    _register_v1_descriptor(descriptor_pool.Default())
    names = (*service_names, V1_SERVICE, reflection.SERVICE_NAME)
    servicer = reflection.aio.ReflectionServicer(names) if isinstance(server, grpc.aio.Server) else \
        reflection.ReflectionServicer(names)
    reflection_pb2_grpc.add_ServerReflectionServicer_to_server(servicer, server)   # v1alpha
    handler = grpc.stream_stream_rpc_method_handler(
        servicer.ServerReflectionInfo, request_deserializer=reflection_pb2.ServerReflectionRequest.FromString,
        response_serializer=reflection_pb2.ServerReflectionResponse.SerializeToString)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(V1_SERVICE, {"ServerReflectionInfo": handler}),))
