"""The thin client: gRPC for frames and session lifecycle, REST (httpx) for queries and exports."""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import httpx
import msgpack
import numpy as np
from embodiedsplat_proto import ingest_pb2 as pb
from embodiedsplat_proto import ingest_pb2_grpc as pb_grpc

from .wire import channel_options


class ServiceError(RuntimeError):
    """A REST call failed; ``problem`` is the RFC 9457 problem document."""

    def __init__(self, status: int, problem: dict):
        super().__init__(f"HTTP {status}: {problem.get('title', '')}: {problem.get('detail', '')}")
        self.status = status
        self.problem = problem


@dataclass
class StreamResult:
    """Outcome of :meth:`Session.stream`: every ack received, in order."""

    acks: list = field(default_factory=list)
    retries: int = 0

    @property
    def rejected(self) -> list:
        return [a for a in self.acks if a.status == pb.FrameAck.STATUS_REJECTED]

    @property
    def keyframes(self) -> int:
        return sum(a.keyframe for a in self.acks)


@dataclass
class Rendered:
    """Answer of :meth:`Session.render`.

    Attributes:
        image: the decoded array: rgb [H, W, 3] uint8; depth [H, W] uint16 millimetres (0 = none);
            heatmap [H, W, 3] uint8 Turbo colours; labels [H, W] uint8 / uint16 (0 = none, class i -> i + 1).
            With ``raw=True``: rgb [H, W, 3] float32 in [0, 1], depth [H, W] float32 metres, heatmap
            [H, W] float32 scores (NaN = uncovered), labels as above.
        content: the bytes as received (a PNG, or a .npy file with ``raw=True``).
        media_type: ``image/png`` or ``application/x-npy``.
        headers: the response headers (``x-score-min`` / ``x-score-max`` for heatmaps, ``x-render-ms``...).
    """

    image: np.ndarray
    content: bytes
    media_type: str
    headers: dict = field(default_factory=dict)

    @property
    def score_range(self) -> tuple[float, float] | None:
        """(lo, hi) scores at the two ends of a heatmap's colour map; None for other modes."""
        if "x-score-min" not in self.headers:
            return None
        return float(self.headers["x-score-min"]), float(self.headers["x-score-max"])

    def save(self, path: str | Path) -> Path:
        """Write the bytes as received (PNG or .npy)."""
        path = Path(path)
        path.write_bytes(self.content)
        return path


class Client:
    """Connection to one EmbodiedSplat server.

    Args:
        grpc_target: ``host:port`` of the gRPC ingest endpoint.
        http_url: base URL of the REST API, e.g. ``http://host:8080``.
        api_key: sent as ``Authorization: Bearer <key>`` on both (when the server has keys on).
    """

    def __init__(self, grpc_target: str, http_url: str, api_key: str | None = None, timeout: float = 60.0):
        self.grpc_target = grpc_target
        self.http_url = http_url.rstrip("/")
        self.api_key = api_key
        self._channel = grpc.insecure_channel(grpc_target, options=channel_options())
        self.stub = pb_grpc.IngestStub(self._channel)
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=self.http_url, headers=headers, timeout=timeout)
        self.metadata = (("authorization", f"Bearer {api_key}"),) if api_key else ()

    # -- lifecycle -------------------------------------------------------------------------------
    def create_session(self, session_id: str = "", name: str = "", depth_source: str = "", variant: str = "",
                       gravity: Sequence[float] | None = None, map_config: Mapping[str, str] | None = None) -> Session:
        """A new session. ``depth_source``: "sensor", "mvs" (colour-only frames), "completion", "supplied",
        "auto", or "" for the server's default. ``variant``: "fast" (or "") or "full" (adds 3D features).
        ``gravity``: the world's gravity direction [gx, gy, gz] (e.g. from an IMU) for the structure prior;
        None: estimated from the map. ``map_config``: the map's semantic storage layout, overrides of the
        server's: ``{"codebook_dtype": "int11", "semantic_weight_dtype": "uint8"}`` is the compact one
        (codebook_dtype: float32, float16, int8 .. int12; semantic_weight_dtype: float32, float16, uint8);
        None: the server's."""
        info = self.stub.CreateSession(
            pb.CreateSessionRequest(session_id=session_id, name=name, depth_source=depth_source, variant=variant,
                                    gravity=[] if gravity is None else [float(v) for v in gravity],
                                    map_config=dict(map_config or {})),
            metadata=self.metadata,
        )
        return Session(self, info.session_id)

    def session(self, session_id: str) -> Session:
        """Handle on an existing session (no call is made)."""
        return Session(self, session_id)

    def sessions(self) -> list[dict]:
        return self._json("GET", "/v1/sessions")["sessions"]

    def close(self) -> None:
        self._channel.close()
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- REST helpers ----------------------------------------------------------------------------
    def _request(self, method: str, path: str, *, retry_s: float = 60.0, **kw) -> httpx.Response:
        """One REST call; a GET whose connection fails (server restarting) is retried with backoff for
        ``retry_s`` (other methods are not: they may have taken effect)."""
        deadline = time.monotonic() + retry_s
        delay = 0.25
        while True:
            try:
                r = self.http.request(method, path, **kw)
                break
            except (httpx.ConnectError, httpx.ReadError, httpx.RemoteProtocolError):
                if method != "GET" or time.monotonic() + delay > deadline:
                    raise
                time.sleep(delay)
                delay = min(delay * 2, 5.0)
        if r.status_code >= 400:
            try:
                problem = r.json()
            except ValueError:
                problem = {"title": r.reason_phrase, "detail": r.text}
            raise ServiceError(r.status_code, problem)
        return r

    def _json(self, method: str, path: str, **kw) -> dict:
        return self._request(method, path, **kw).json()


_LOST = ("stream removed", "rst_stream", "socket closed", "connection reset", "broken pipe")


def _connection_lost(exc: grpc.RpcError) -> bool:
    """The call ended because the server went away (restart, crash, network), not because of its answer:
    UNAVAILABLE, or the UNKNOWN / INTERNAL / CANCELLED gRPC reports when a connection dies mid-stream."""
    code = exc.code()
    if code == grpc.StatusCode.UNAVAILABLE:
        return True
    details = (exc.details() or "").lower()
    return code in (grpc.StatusCode.UNKNOWN, grpc.StatusCode.INTERNAL, grpc.StatusCode.CANCELLED) and \
        any(m in details for m in _LOST)


class Session:
    """One server-side session (scene map)."""

    def __init__(self, client: Client, session_id: str):
        self.client = client
        self.id = session_id
        # x-session-id lets a gateway pin every call of a session to one server (deploy/envoy.yaml)
        self.metadata = (*client.metadata, ("x-session-id", session_id))
        self.headers = {"x-session-id": session_id}

    def __repr__(self) -> str:
        return f"Session({self.id!r})"

    def info(self) -> pb.SessionInfo:
        """Session state over gRPC (includes ``last_seq``, the resume point)."""
        return self.client.stub.GetSession(pb.GetSessionRequest(session_id=self.id), metadata=self.metadata)

    def stats(self) -> dict:
        return self.client._json("GET", f"/v1/sessions/{self.id}", headers=self.headers)

    def close(self, snapshot: bool = False) -> pb.SessionInfo:
        return self.client.stub.CloseSession(
            pb.CloseSessionRequest(session_id=self.id, snapshot=snapshot), metadata=self.metadata
        )

    def add_frame(self, frame: pb.Frame) -> pb.FrameAck:
        """Send one frame (unary); a bad frame raises ``grpc.RpcError`` INVALID_ARGUMENT."""
        frame.session_id = self.id
        return self.client.stub.AddFrame(frame, metadata=self.metadata)

    def resume_point(self, timeout: float = 60.0) -> int:
        """The server's ``last_seq`` once the session's queue is empty: every frame up to it is applied and
        durable, every frame after it has to be sent (again). Frames still queued are waited for, so none
        is sent twice."""
        deadline = time.monotonic() + timeout
        while True:
            info = self.info()
            if info.queue_depth == 0 or time.monotonic() > deadline:
                return info.last_seq
            time.sleep(0.02)

    def stream(
        self,
        frames: Iterable[pb.Frame],
        *,
        progress: bool = False,
        total: int | None = None,
        resume: bool = False,
        max_retries: int = 5,
        backoff_s: float = 0.5,
        max_backoff_s: float = 5.0,
        reconnect_timeout_s: float = 120.0,
        max_in_flight: int = 64,
        on_ack: Callable[[pb.FrameAck], None] | None = None,
    ) -> StreamResult:
        """Stream frames (``seq`` strictly increasing) and consume their acks.

        ``on_ack(ack)`` is called for every ack as it arrives (progress, checkpoints of the sender).
        ``resume``: skip the frames the server already has (``seq <= last_seq``, see :meth:`resume_point`),
        e.g. after a crash of this process or of the server.

        On UNAVAILABLE (the server restarting, a network cut) the stream is re-opened with exponential
        backoff (``backoff_s`` doubling up to ``max_backoff_s``, for ``reconnect_timeout_s`` at most) and
        resumes after the last sequence number the server has applied and made durable: no acknowledged
        frame is lost and none is applied twice. ``max_retries`` bounds the reconnects of one call.
        Rejected frames come back as acks with status STATUS_REJECTED (see ``StreamResult.rejected``).
        """
        from tqdm import tqdm

        source = iter(frames)
        if resume:
            last = self.resume_point()
            source = (f for f in source if f.seq > last)
        lock = threading.Lock()
        pending: collections.deque[pb.Frame] = collections.deque()  # sent, not acknowledged
        result = StreamResult()
        bar = tqdm(total=total, disable=not progress, unit="frame", desc=f"session {self.id}")
        resend: collections.deque[pb.Frame] = collections.deque()
        try:
            while True:
                stop = threading.Event()
                window = threading.Semaphore(max_in_flight)

                def requests(stop=stop, window=window):
                    while True:
                        while not window.acquire(timeout=0.05):
                            if stop.is_set():
                                return
                        with lock:
                            if stop.is_set():
                                return
                            if resend:
                                frame = resend.popleft()
                            else:
                                frame = next(source, None)
                                if frame is None:
                                    return
                                frame.session_id = self.id
                            pending.append(frame)
                        yield frame

                call = self.client.stub.StreamFrames(requests(), metadata=self.metadata)
                try:
                    for ack in call:
                        with lock:
                            while pending and pending[0].seq <= ack.seq:
                                pending.popleft()
                                window.release()
                        result.acks.append(ack)
                        bar.update(1)
                        if on_ack is not None:
                            on_ack(ack)
                    stop.set()
                    return result
                except grpc.RpcError as exc:
                    stop.set()
                    if not _connection_lost(exc) or result.retries >= max_retries:
                        raise
                    result.retries += 1
                    last = self._wait_last_seq(backoff_s, max_backoff_s, reconnect_timeout_s)
                    with lock:
                        keep = [f for f in list(pending) + list(resend) if f.seq > last]
                        pending.clear()
                        resend.clear()
                        resend.extend(keep)
        finally:
            bar.close()

    def _wait_last_seq(self, backoff_s: float, max_backoff_s: float, timeout_s: float) -> int:
        """The resume point once the server answers again (exponential backoff until ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        attempt = 0
        while True:
            time.sleep(min(backoff_s * 2**attempt, max_backoff_s))
            attempt += 1
            try:
                return self.resume_point()
            except grpc.RpcError as exc:
                if not _connection_lost(exc) or time.monotonic() > deadline:
                    raise

    # -- REST ------------------------------------------------------------------------------------
    def query(
        self, text: str | list[str] | None = None, *, embedding=None, top_k: int = 10, boxes: int = 3
    ) -> dict:
        """Best-matching Gaussians (xyz, score) and region boxes for each text (or raw embedding)."""
        body: dict = {"top_k": top_k, "boxes": boxes}
        if embedding is not None:
            body["embedding"] = np.asarray(embedding, dtype=np.float32).tolist()
        elif isinstance(text, str):
            body["text"] = text
        else:
            body["texts"] = list(text)
        return self.client._json("POST", f"/v1/sessions/{self.id}/query", json=body, headers=self.headers)

    def segment(self, classes: list[str], *, labels: bool = False) -> dict:
        """Per-class Gaussian counts; with ``labels`` also per-Gaussian labels (numpy, via msgpack)."""
        r = self.client._request(
            "POST", f"/v1/sessions/{self.id}/segment", json={"classes": list(classes), "labels": labels},
            headers={"Accept": "application/vnd.msgpack", **self.headers},
        )
        out = msgpack.unpackb(r.content)
        if labels:
            out["labels"] = np.frombuffer(out["labels"], dtype="<i4")
            out["confidence"] = np.frombuffer(out["confidence"], dtype="<f4")
        return out

    def export(self, path: str | Path, format: str = "ply", semantics: bool = False) -> Path:
        """Download the map: ``ply`` (plain INRIA 3DGS PLY; ``semantics=True`` adds the semantic properties),
        ``splat`` (32-byte records for web viewers) or ``zip`` (PLY with semantics + codebook + meta)."""
        path = Path(path)
        params = {"format": format} | ({"semantics": "true"} if semantics else {})
        with self.client.http.stream("GET", f"/v1/sessions/{self.id}/export", params=params,
                                      headers=self.headers) as r:
            if r.status_code >= 400:
                r.read()
                raise ServiceError(r.status_code, r.json())
            with open(path, "wb") as f:
                for chunk in r.iter_bytes(1 << 20):
                    f.write(chunk)
        return path

    def render(
        self,
        pose,
        intrinsics,
        width: int,
        height: int,
        mode: str = "rgb",
        *,
        text: str | None = None,
        embedding=None,
        classes: list[str] | None = None,
        embeddings=None,
        raw: bool = False,
        **options,
    ) -> Rendered:
        """Render the map from a camera (``POST /v1/sessions/{id}/render``).

        Args:
            pose: [4, 4] camera-to-world (OpenCV axes), any array-like.
            intrinsics: (fx, fy, cx, cy) in pixels, or a dict with those keys.
            mode: ``rgb``, ``depth``, ``heatmap`` (with ``text`` or ``embedding``) or ``labels``
                (with ``classes`` or ``embeddings``).
            raw: ask for the raw array (``application/x-npy``) instead of a PNG.
            options: further request fields: ``score_range=(lo, hi)``, ``background``, ``min_alpha``, ``topk``.
        """
        import io

        if not isinstance(intrinsics, dict):
            fx, fy, cx, cy = (float(v) for v in intrinsics)
            intrinsics = {"fx": fx, "fy": fy, "cx": cx, "cy": cy}
        body: dict = {"pose": np.asarray(pose, dtype=np.float64).reshape(4, 4).tolist(), "intrinsics": intrinsics,
                      "width": int(width), "height": int(height), "mode": mode, **options}
        for name, value in (("text", text), ("classes", classes)):
            if value is not None:
                body[name] = value
        for name, value in (("embedding", embedding), ("embeddings", embeddings)):
            if value is not None:
                body[name] = np.asarray(value, dtype=np.float32).tolist()
        accept = "application/x-npy" if raw else "image/png"
        r = self.client._request("POST", f"/v1/sessions/{self.id}/render", json=body,
                                 headers={"Accept": accept, **self.headers})
        media = r.headers.get("content-type", "").split(";")[0]
        if media == "application/x-npy":
            image = np.load(io.BytesIO(r.content), allow_pickle=False)
        else:
            from PIL import Image

            with Image.open(io.BytesIO(r.content)) as im:
                image = np.asarray(im)
            if mode == "depth":
                image = image.astype(np.uint16)  # PIL reads 16-bit PNGs as int32 ("I") on some versions
        return Rendered(image, r.content, media, dict(r.headers))

    def snapshot(self) -> dict:
        return self.client._json("POST", f"/v1/sessions/{self.id}/snapshot", headers=self.headers)

    def delete(self) -> None:
        self.client._request("DELETE", f"/v1/sessions/{self.id}", headers=self.headers)
