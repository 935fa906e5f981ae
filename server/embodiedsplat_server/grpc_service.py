"""gRPC front end: the Ingest service, API-key interceptor, health and reflection (v1 and v1alpha).

The protobuf side of the server (with ``codec``, the frame decoder): wire frames go to the session
domain as a sequence number and a decoder, its plain :class:`~.sessions.FrameResult` and session
state come back as ``FrameAck`` / ``SessionInfo``.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import logging
import threading
from dataclasses import dataclass

import grpc
from embodiedsplat_proto import ingest_pb2 as pb
from embodiedsplat_proto import ingest_pb2_grpc as pb_grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from google.protobuf.message import DecodeError

from .codec import decode_frame, frame_pose, header_record
from .errors import ServiceError
from .sessions import FrameResult, FrameStatus, Session, SessionManager
from .auth import ApiKeys
from .quotas import KeyRateLimiter, RateLimited
from .grpc_guard import DecodeErrorInterceptor
from .grpc_errors import abort, rich_status
from .grpc_reflection import enable_reflection
from .validation import check_create, check_gravity, check_map_config, check_variant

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

    def __init__(self, keys: list[str], rate_limiter: KeyRateLimiter | None = None):
        self.keys = ApiKeys(keys)   # digests compared in constant time
        self.rate_limiter = rate_limiter or KeyRateLimiter(0, 1)

    async def intercept_service(self, continuation, details):
        if details.method.startswith(_OPEN):
            return await continuation(details)
        key = bearer(details.invocation_metadata)
        status, message, trailers = grpc.StatusCode.UNAUTHENTICATED, "missing or invalid API key", ()
        if self.keys.check(key):
            try:
                self.rate_limiter.admit(key)   # one token per call (a stream is one call)
                return await continuation(details)
            except RateLimited as exc:
                status, message = grpc.StatusCode.RESOURCE_EXHAUSTED, exc.message
                trailers = (("retry-after", exc.retry_after),
                            *rich_status(status, message, limit=exc.limit, limit_value=exc.limit_value).trailing_metadata)
        handler = await continuation(details)

        async def deny_unary(request, context):
            context.set_trailing_metadata(trailers)
            await context.abort(status, message)

        async def deny_stream(request_iterator, context):
            context.set_trailing_metadata(trailers)
            await context.abort(status, message)

        if handler is None:
            return None
        if handler.request_streaming:
            return grpc.stream_stream_rpc_method_handler(deny_stream) if handler.response_streaming else \
                grpc.stream_unary_rpc_method_handler(deny_stream)
        return grpc.unary_unary_rpc_method_handler(deny_unary) if not handler.response_streaming else \
            grpc.unary_stream_rpc_method_handler(deny_unary)


def pb_code(name: str) -> int:
    """The numeric gRPC status code of a code name ("INVALID_ARGUMENT" -> 3)."""
    return getattr(grpc.StatusCode, name).value[0]


_ACK_STATUS = {FrameStatus.APPLIED: pb.FrameAck.STATUS_APPLIED, FrameStatus.SKIPPED: pb.FrameAck.STATUS_SKIPPED,
               FrameStatus.REJECTED: pb.FrameAck.STATUS_REJECTED}


def frame_ack(r: FrameResult) -> pb.FrameAck:
    return pb.FrameAck(
        seq=r.seq, status=_ACK_STATUS[r.status], code=pb_code(r.code) if r.code else 0, field=r.field,
        error=r.error, keyframe=r.keyframe, queue_depth=r.queue_depth, num_gaussians=r.num_gaussians,
        codebook_size=r.codebook_size, frames_processed=r.frames_processed, processing_ms=r.processing_ms,
        queue_wait_ms=r.queue_wait_ms, durable=r.durable, reference_only=r.reference_only, note=r.note,
    )


class LoopPost:
    """Callbacks from other threads (session workers, the frame log's committer) onto the event loop,
    batched: every callback posted before the loop runs them costs one wake-up of the loop (one write to
    its self-pipe). ``loop.call_soon_threadsafe`` per callback was two wake-ups per frame (its queue slot,
    then its ack), each a socket write that releases the GIL and waits for the busy loop to give it back
    (a quarter of a session worker's time per skipped 7-Scenes frame).

    ``post(fn, *args, wake=False)`` only queues the callback: it runs with the next one that wakes the loop
    (the caller makes sure one follows)."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.loop = loop
        self._items: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._scheduled = False

    def post(self, fn, *args, wake: bool = True) -> None:
        with self._lock:
            self._items.append((fn, args))
            if self._scheduled or not wake:
                return
            self._scheduled = True
        try:
            self.loop.call_soon_threadsafe(self._drain)
        except RuntimeError:   # the loop is closed (shutdown): nobody waits for the callbacks
            with self._lock:
                self._items.clear()
                self._scheduled = False

    def _drain(self) -> None:
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self._scheduled = False
        for fn, args in items:
            try:
                fn(*args)
            except Exception:  # noqa: BLE001 - one bad callback must not drop the others
                log.exception("callback %r failed", fn)


@dataclass(frozen=True)
class Received:
    """A frame message as it came off the wire: its bytes (what the session's frame log stores) and
    their parse (``msg`` None when the bytes are not a Frame message)."""

    raw: bytes
    msg: pb.Frame | None
    error: str = ""

    @classmethod
    def parse(cls, raw: bytes) -> Received:   # the request deserializer of AddFrame / StreamFrames
        try:
            return cls(raw, pb.Frame.FromString(raw))
        except DecodeError as exc:
            return cls(raw, None, f"not a Frame message ({exc})")

    def frame(self) -> pb.Frame:
        if self.msg is None:
            raise ServiceError("INVALID_ARGUMENT", 422, self.error)
        return self.msg


def add_ingest_servicer(servicer: IngestServicer, server) -> None:
    """``ingest_pb2_grpc.add_IngestServicer_to_server``, except that frames arrive as :class:`Received`
    (their bytes kept) instead of parsed messages."""
    unary, f = grpc.unary_unary_rpc_method_handler, pb.SessionInfo.SerializeToString
    handlers = {
        "CreateSession": unary(servicer.CreateSession, pb.CreateSessionRequest.FromString, f),
        "GetSession": unary(servicer.GetSession, pb.GetSessionRequest.FromString, f),
        "CloseSession": unary(servicer.CloseSession, pb.CloseSessionRequest.FromString, f),
        "StreamFrames": grpc.stream_stream_rpc_method_handler(servicer.StreamFrames, Received.parse,
                                                              pb.FrameAck.SerializeToString),
        "AddFrame": unary(servicer.AddFrame, Received.parse, pb.FrameAck.SerializeToString),
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    server.add_registered_method_handlers(SERVICE_NAME, handlers)


_SESSION_STATE = {"open": pb.SESSION_STATE_OPEN, "closed": pb.SESSION_STATE_CLOSED,
                  "evicted": pb.SESSION_STATE_EVICTED}


def session_info(s: Session) -> pb.SessionInfo:
    c = s.counters
    return pb.SessionInfo(
        session_id=s.id, name=s.name, state=s.state, session_state=_SESSION_STATE.get(s.state, pb.SESSION_STATE_UNSPECIFIED),
        frames_received=c.frames_received, frames_processed=c.frames_processed, frames_rejected=c.frames_rejected,
        keyframes=c.keyframes, num_gaussians=s.num_gaussians, codebook_size=s.codebook_size, last_seq=c.last_seq,
        queue_depth=s.queue_depth, last_error=c.last_error, embedding_space=s.embedding_space,
        memory_bytes=s.memory_bytes, semantic_memory_bytes=s.semantic_bytes, memory_cap_bytes=s.memory_cap_bytes,
        memory_capped=s.memory_capped, created_unix_s=s.created, depth_source=s.depth_source,
        variant=s.variant, gravity=s.gravity or [], map_config=s.map_config,
    )


async def _abort(context, exc: ServiceError):
    await abort(context, getattr(grpc.StatusCode, exc.code), exc.message, exc.field,
                getattr(exc, "limit", ""), getattr(exc, "limit_value", None))


class IngestServicer(pb_grpc.IngestServicer):
    def __init__(self, manager: SessionManager):
        self.manager = manager
        self._post: LoopPost | None = None

    def _poster(self, loop) -> LoopPost:
        post = self._post
        if post is None or post.loop is not loop:
            post = self._post = LoopPost(loop)
        return post

    def _key(self, context) -> str | None:
        return bearer(context.invocation_metadata())

    async def CreateSession(self, request, context):
        try:
            check_create(request.session_id, request.name, request.depth_source)
            variant, gravity = check_variant(request.variant), check_gravity(request.gravity)
            map_config = check_map_config(dict(request.map_config))
            s = self.manager.create(request.session_id, request.name, self._key(context), request.depth_source,
                                    variant=variant, gravity=gravity, map_config=map_config)
        except ServiceError as exc:
            await _abort(context, exc)
        return session_info(s)

    async def GetSession(self, request, context):
        try:
            return session_info(self.manager.get(request.session_id, self._key(context)))
        except ServiceError as exc:
            await _abort(context, exc)

    async def CloseSession(self, request, context):
        try:
            s = await asyncio.to_thread(self.manager.close, request.session_id, self._key(context), request.snapshot)
        except ServiceError as exc:
            await _abort(context, exc)
        return session_info(s)

    async def _admit(self, session, received: Received, loop) -> asyncio.Future:
        """Queue a frame on ``session`` (a slot is held); the future resolves to its :class:`FrameResult`."""
        fut = loop.create_future()
        post = self._poster(loop).post
        half_queue = max(1, self.manager.settings.queue_size // 2)

        def resolve(result):
            fut.done() or fut.set_result(result)

        def done(result):  # worker / group-commit thread
            post(resolve, result)

        def released():   # worker thread: the slot frees once the frame is applied, before its fsync
            # while the worker still has half a queue of frames it needs no new one soon: the release rides
            # with the next wake-up (this frame's ack, at the latest), sparing a wake-up of the loop and
            # the GIL hand-over it costs the worker per frame
            post(session.slots.release, wake=session.frames_queued < half_queue)

        try:
            msg = received.frame()
            self._check_open(session, msg)
            # decoded in the session's decode pool, not on the event loop, and only if the keyframe test
            # on the pose (read from the header) does not skip the frame; the bytes go to the frame log
            settings = self.manager.settings
            session.accept(msg.seq, functools.partial(decode_frame, msg, settings.max_image_pixels,
                                                       settings.world_bound_m),
                           done, record=received.raw, released=released,
                           pose=frame_pose(msg, settings.world_bound_m),
                           header=functools.partial(header_record, msg) if settings.log_skipped_headers else None)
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
            session = self.manager.get(request.frame().session_id, self._key(context))
            await session.slots.acquire()
            result = await (await self._admit(session, request, loop))
        except ServiceError as exc:
            await _abort(context, exc)
        if result.status is FrameStatus.REJECTED:
            code = {"INVALID_ARGUMENT": grpc.StatusCode.INVALID_ARGUMENT,
                    "RESOURCE_EXHAUSTED": grpc.StatusCode.RESOURCE_EXHAUSTED,
                    "UNAVAILABLE": grpc.StatusCode.UNAVAILABLE}.get(result.code, grpc.StatusCode.INTERNAL)
            await abort(context, code, result.error, result.field)
        return frame_ack(result)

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
                        session = self.manager.get(msg.frame().session_id, key)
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
                yield frame_ack(await item)
        finally:
            if not task.done():
                task.cancel()


def build_server(manager: SessionManager, host: str, port: int) -> tuple[grpc.aio.Server, int, health.HealthServicer]:
    """A started-ready grpc.aio server with Ingest, health and reflection; returns (server, bound_port, health)."""
    from embodiedsplat_client.wire import server_options

    settings = manager.settings
    interceptors = [DecodeErrorInterceptor(SERVICE_NAME)] + ([ApiKeyInterceptor(settings.api_keys, manager.rate_limiter)] if settings.api_keys else [])
    server = grpc.aio.server(interceptors=interceptors, options=server_options(settings.max_message_bytes))
    add_ingest_servicer(IngestServicer(manager), server)
    health_servicer = health.aio.HealthServicer() if hasattr(health, "aio") else health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    enable_reflection((SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name), server)
    bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        raise OSError(f"cannot bind gRPC to {host}:{port}")
    return server, bound, health_servicer
