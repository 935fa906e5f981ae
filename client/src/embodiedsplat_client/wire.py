"""Wire settings that client and server must agree on, and frame encoding helpers.

The server imports this module too, so message-size limits and keepalive settings are defined once.
"""

from __future__ import annotations

import numpy as np

from embodiedsplat_proto import ingest_pb2 as pb

MAX_MESSAGE_BYTES = 64 * 1024 * 1024
"""Largest gRPC message either side accepts (a raw 1296x968 RGB-D frame is ~6 MiB)."""

KEEPALIVE_TIME_MS = 30_000
KEEPALIVE_TIMEOUT_MS = 10_000


def _shared_options(max_message_bytes: int) -> list[tuple[str, int]]:
    """Message limits and keepalive pings, the same on both sides."""
    return [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.keepalive_time_ms", KEEPALIVE_TIME_MS),
        ("grpc.keepalive_timeout_ms", KEEPALIVE_TIMEOUT_MS),
        ("grpc.keepalive_permit_without_calls", 1),
    ]


def channel_options(max_message_bytes: int = MAX_MESSAGE_BYTES) -> list[tuple[str, int]]:
    """Client channel options: message limits and keepalive pings the server permits."""
    return _shared_options(max_message_bytes) + [("grpc.http2.max_pings_without_data", 0)]


def server_options(max_message_bytes: int = MAX_MESSAGE_BYTES) -> list[tuple[str, int]]:
    """Server options matching :func:`channel_options` (pings every 30 s are allowed)."""
    return _shared_options(max_message_bytes) + [
        ("grpc.http2.min_recv_ping_interval_without_data_ms", KEEPALIVE_TIME_MS // 3),
        ("grpc.http2.max_ping_strikes", 0),
    ]


def encode_frame(
    *,
    pose,
    intrinsics,
    color: bytes | np.ndarray,
    depth: bytes | np.ndarray | None = None,
    seq: int = 0,
    session_id: str = "",
    timestamp: float = 0.0,
    depth_scale: float = 0.0,
    instance_ids: np.ndarray | None = None,
    instance_features: np.ndarray | None = None,
    embedding_space: str = "",
) -> pb.Frame:
    """Build a :class:`Frame` message.

    Args:
        pose: [4, 4] camera-to-world (OpenCV axes).
        intrinsics: (fx, fy, cx, cy) or a 3x3 K.
        color: JPEG / PNG bytes, or an [H, W, 3] uint8 array (sent raw).
        depth: 16-bit PNG bytes, or an [H, W] uint16 (raw units, ``depth_scale`` per metre, default
            1000) or float32 (metres) array; None: a colour-only frame (a session whose depth source
            estimates depth, e.g. "mvs").
        seq: the frame's sequence number (strictly increasing within a session).
        timestamp: capture time in seconds (``Frame.timestamp_s``; informational).
        instance_ids: optional [H, W] int instance id per pixel (-1 = none), with
        instance_features: [N, D] float32 features (supplied perception) in ``embedding_space``.
    """
    K = np.asarray(intrinsics, dtype=np.float64)
    fx, fy, cx, cy = (K[0, 0], K[1, 1], K[0, 2], K[1, 2]) if K.ndim == 2 else K.tolist()
    msg = pb.Frame(
        session_id=session_id, seq=int(seq), timestamp_s=float(timestamp),
        intrinsics=pb.Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy),
        pose=np.asarray(pose, dtype=np.float64).reshape(-1).tolist(),
    )
    if isinstance(color, (bytes, bytearray, memoryview)):
        data = bytes(color)
        enc = pb.ColorImage.ENCODING_PNG if data[:8] == b"\x89PNG\r\n\x1a\n" else pb.ColorImage.ENCODING_JPEG
        msg.color.CopyFrom(pb.ColorImage(encoding=enc, data=data))
    else:
        arr = np.ascontiguousarray(color, dtype=np.uint8)
        msg.color.CopyFrom(pb.ColorImage(
            encoding=pb.ColorImage.ENCODING_RAW_RGB8, data=arr.tobytes(), height=arr.shape[0], width=arr.shape[1]
        ))
    if depth is None:
        pass
    elif isinstance(depth, (bytes, bytearray, memoryview)):
        msg.depth.CopyFrom(pb.DepthImage(encoding=pb.DepthImage.ENCODING_PNG16, data=bytes(depth), scale=depth_scale))
    else:
        arr = np.asarray(depth)
        if arr.dtype == np.uint16:
            enc, data = pb.DepthImage.ENCODING_RAW_U16, np.ascontiguousarray(arr, dtype="<u2").tobytes()
        else:
            enc, data = pb.DepthImage.ENCODING_RAW_F32, np.ascontiguousarray(arr, dtype="<f4").tobytes()
            depth_scale = depth_scale or 1.0
        msg.depth.CopyFrom(pb.DepthImage(
            encoding=enc, data=data, height=arr.shape[0], width=arr.shape[1], scale=depth_scale
        ))
    if instance_ids is not None:
        feats = np.ascontiguousarray(instance_features, dtype="<f4")
        msg.perception.CopyFrom(pb.SuppliedPerception(
            instance_ids=np.ascontiguousarray(instance_ids, dtype="<i4").tobytes(),
            features=feats.tobytes(), num_instances=feats.shape[0], dim=feats.shape[1] if feats.ndim == 2 else 0,
            embedding_space=embedding_space,
        ))
    return msg
