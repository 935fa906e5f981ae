"""gRPC request bytes that are not a valid message: the caller's INVALID_ARGUMENT, not UNKNOWN.

gRPC answers a raising request deserializer with UNKNOWN ("Unexpected DecodeError"); here the
deserializer returns a marker instead, and the wrapped handler aborts with INVALID_ARGUMENT.
"""

from __future__ import annotations

import grpc

from .sessions import ServiceError


class _Undecodable:
    """What a lenient deserializer returns for bytes that are not a valid message."""

    def __init__(self, error: Exception):
        self.error = error

    def abort_message(self) -> str:
        return f"request is not a valid protobuf message: {self.error}"


def _lenient(deserialize):
    """Deserializer that returns :class:`_Undecodable` instead of raising: gRPC's own answer to a
    deserializer error is UNKNOWN, a garbage message is the caller's INVALID_ARGUMENT."""
    def parse(raw: bytes):
        try:
            return deserialize(raw)
        except Exception as exc:  # noqa: BLE001 - DecodeError, and invalid UTF-8 in string fields
            return _Undecodable(exc)
    return parse


class DecodeErrorInterceptor(grpc.aio.ServerInterceptor):
    """Undecodable request bytes of ``service``'s methods -> INVALID_ARGUMENT (unary), or the stream ends
    with it (frames before the bad message were taken)."""

    def __init__(self, service: str):
        self.prefix = f"/{service}/"

    async def intercept_service(self, continuation, details):
        handler = await continuation(details)
        if handler is None or handler.request_deserializer is None or not details.method.startswith(self.prefix):
            return handler
        parse = _lenient(handler.request_deserializer)
        ser = handler.response_serializer
        if handler.request_streaming and handler.response_streaming:
            async def stream_stream(request_iterator, context):
                async for item in handler.stream_stream(_checked(request_iterator), context):
                    yield item
            return grpc.stream_stream_rpc_method_handler(stream_stream, request_deserializer=parse,
                                                         response_serializer=ser)
        if handler.request_streaming:
            async def stream_unary(request_iterator, context):
                return await handler.stream_unary(_checked(request_iterator), context)
            return grpc.stream_unary_rpc_method_handler(stream_unary, request_deserializer=parse,
                                                        response_serializer=ser)
        inner = handler.unary_stream or handler.unary_unary
        if handler.response_streaming:
            async def unary_stream(request, context):
                if isinstance(request, _Undecodable):
                    await context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.abort_message())
                async for item in inner(request, context):
                    yield item
            return grpc.unary_stream_rpc_method_handler(unary_stream, request_deserializer=parse,
                                                        response_serializer=ser)

        async def unary_unary(request, context):
            if isinstance(request, _Undecodable):
                await context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.abort_message())
            return await inner(request, context)
        return grpc.unary_unary_rpc_method_handler(unary_unary, request_deserializer=parse, response_serializer=ser)


async def _checked(request_iterator):
    async for msg in request_iterator:
        if isinstance(msg, _Undecodable):   # the servicer's stream reader maps it to an abort
            raise ServiceError("INVALID_ARGUMENT", 422, msg.abort_message())
        yield msg
