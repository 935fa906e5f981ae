"""gRPC front end: the Ingest service, API-key interceptor, health and reflection."""

from __future__ import annotations

import asyncio
import logging

import grpc
from embodiedsplat_client._proto import ingest_pb2 as pb
from embodiedsplat_client._proto import ingest_pb2_grpc as pb_grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from .auth import ApiKeys
from .grpc_guard import DecodeErrorInterceptor
from .sessions import ServiceError, SessionManager, pb_code
from .validation import check_create

log = logging.getLogger("embodiedsplat.server")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Ingest"].full_name
_OPEN = ("/grpc.health.v1.Health/", "/grpc.reflection.")


def bearer(metadata) -> str | None:
    for key, value in metadata or ():
        if key == "authorization" and value.startswith("Bearer "):
            return value[len("Bearer "):]
    return None


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """Refuses calls without a valid ``authorization: Bearer <key>`` (health and reflection stay open)."""

    def __init__(self, keys: list[str]):
        self.keys = ApiKeys(keys)   # digests compared in constant time

    async def intercept_service(self, continuation, details):
        if details.method.startswith(_OPEN) or self.keys.check(bearer(details.invocation_metadata)):
            return await continuation(details)
        handler = await continuation(details)

        async def deny_unary(request, context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or invalid API key")

        async def deny_stream(request_iterator, context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or invalid API key")

        if handler is None:
            return None
        if handler.request_streaming:
            return grpc.stream_stream_rpc_method_handler(deny_stream) if handler.response_streaming else \
                grpc.stream_unary_rpc_method_handler(deny_stream)
        return grpc.unary_unary_rpc_method_handler(deny_unary) if not handler.response_streaming else \
            grpc.unary_stream_rpc_method_handler(deny_unary)


async def _abort(context, exc: ServiceError):
    await context.abort(getattr(grpc.StatusCode, exc.code), exc.message)


class IngestServicer(pb_grpc.IngestServicer):
    def __init__(self, manager: SessionManager):
        self.manager = manager

    def _key(self, context) -> str | None:
        return bearer(context.invocation_metadata())

    async def CreateSession(self, request, context):
        try:
            check_create(request.session_id, request.name)
            s = self.manager.create(request.session_id, request.name, self._key(context))
        except ServiceError as exc:
            await _abort(context, exc)
        return s.proto_info()

    async def GetSession(self, request, context):
        try:
            return self.manager.get(request.session_id, self._key(context)).proto_info()
        except ServiceError as exc:
            await _abort(context, exc)

    async def CloseSession(self, request, context):
        try:
            s = await asyncio.to_thread(self.manager.close, request.session_id, self._key(context), request.snapshot)
        except ServiceError as exc:
            await _abort(context, exc)
        return s.proto_info()

    async def _admit(self, session, msg, loop) -> asyncio.Future:
        """Queue ``msg`` on ``session`` (a slot is held); the future resolves to its ack."""
        fut = loop.create_future()

        def resolve(ack):
            fut.done() or fut.set_result(ack)
            session.slots.release()

        def done(ack):  # worker thread
            loop.call_soon_threadsafe(resolve, ack)

        try:
            self._check_open(session, msg)
            session.accept(msg, done)
        except BaseException:
            session.slots.release()
            raise
        return fut

    def _check_open(self, session, msg) -> None:
        if self.manager.draining:
            raise ServiceError("UNAVAILABLE", 503, "server is draining; retry against another instance")
        if msg.session_id and msg.session_id != session.id:
            raise ServiceError("INVALID_ARGUMENT", 422,
                               f"frame for session {msg.session_id!r} on a stream of session {session.id!r}")
        session.check_memory()   # MemoryCapReached -> RESOURCE_EXHAUSTED

    async def AddFrame(self, request, context):
        loop = asyncio.get_running_loop()
        try:
            session = self.manager.get(request.session_id, self._key(context))
            await session.slots.acquire()
            ack = await (await self._admit(session, request, loop))
        except ServiceError as exc:
            await _abort(context, exc)
        if ack.status == pb.FrameAck.REJECTED:
            code = {pb_code("INVALID_ARGUMENT"): grpc.StatusCode.INVALID_ARGUMENT,
                    pb_code("RESOURCE_EXHAUSTED"): grpc.StatusCode.RESOURCE_EXHAUSTED}.get(
                ack.code, grpc.StatusCode.INTERNAL)
            await context.abort(code, ack.error)
        return ack

    async def StreamFrames(self, request_iterator, context):
        loop = asyncio.get_running_loop()
        key = self._key(context)
        pending: asyncio.Queue = asyncio.Queue()

        async def reader():
            session, held = None, False
            try:
                while True:
                    if session is not None:
                        await session.slots.acquire()    # backpressure: do not read while full
                        held = True
                    try:
                        msg = await request_iterator.__anext__()
                    except StopAsyncIteration:
                        break
                    if session is None:
                        session = self.manager.get(msg.session_id, key)
                        await session.slots.acquire()
                        held = True
                    held = False                          # _admit owns the slot from here on
                    pending.put_nowait(await self._admit(session, msg, loop))
                pending.put_nowait(None)
            except ServiceError as exc:
                pending.put_nowait(exc)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - e.g. the client went away
                pending.put_nowait(exc)
            finally:
                if held:
                    session.slots.release()

        task = asyncio.create_task(reader())
        try:
            while True:
                item = await pending.get()
                if item is None:
                    break
                if isinstance(item, ServiceError):
                    await _abort(context, item)
                if isinstance(item, Exception):
                    raise item
                yield await item
        finally:
            if not task.done():
                task.cancel()


def build_server(manager: SessionManager, host: str, port: int) -> tuple[grpc.aio.Server, int, health.HealthServicer]:
    """A started-ready grpc.aio server with Ingest, health and reflection; returns (server, bound_port, health)."""
    from embodiedsplat_client.wire import server_options

    settings = manager.settings
    interceptors = [DecodeErrorInterceptor(SERVICE_NAME)] + ([ApiKeyInterceptor(settings.api_keys)] if settings.api_keys else [])
    server = grpc.aio.server(interceptors=interceptors, options=server_options(settings.max_message_bytes))
    pb_grpc.add_IngestServicer_to_server(IngestServicer(manager), server)
    health_servicer = health.aio.HealthServicer() if hasattr(health, "aio") else health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME), server
    )
    bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        raise OSError(f"cannot bind gRPC to {host}:{port}")
    return server, bound, health_servicer
