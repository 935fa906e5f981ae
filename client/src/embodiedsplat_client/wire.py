"""Wire settings that client and server must agree on, and frame encoding helpers.

The server imports this module too, so message-size limits and keepalive settings are defined once.
"""

from __future__ import annotations

import struct
import zlib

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


IDS_ENCODINGS = ("auto", "raw-i32", "raw-u8", "raw-u16", "png")
"""``encode_frame(instance_ids_encoding=)`` values; "auto": a PNG while the ids fit 16 bits (see there)."""

_SP = pb.SuppliedPerception
_IDS_RAW = {"raw-u8": (np.uint8, _SP.INSTANCE_IDS_ENCODING_RAW_U8),
            "raw-u16": (np.dtype("<u2"), _SP.INSTANCE_IDS_ENCODING_RAW_U16)}


def encode_instance_ids(ids: np.ndarray, encoding: str = "auto") -> tuple[bytes, int]:
    """[H, W] integer instance ids (-1 = none) -> (bytes, ``SuppliedPerception.InstanceIdsEncoding``).

    Lossless in every encoding: "raw-u8" / "raw-u16" store -1 as 255 / 65535 (ids up to 254 / 65534),
    "png" is an 8-bit greyscale PNG when the ids fit "raw-u8", else 16-bit. "auto" is "png" when the ids fit
    16 bits (a segmentation image compresses ~100x: ~3-20 KB at 640x480 against 1.2 MB raw int32), else
    "raw-i32". Ids that do not fit the encoding asked for raise ValueError."""
    if encoding not in IDS_ENCODINGS:
        raise ValueError(f"instance_ids_encoding: got {encoding!r}, expected one of {', '.join(IDS_ENCODINGS)}")
    ids = np.asarray(ids)
    if ids.ndim != 2 or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"instance_ids: got shape {ids.shape} {ids.dtype}, expected [H, W] integers")
    if encoding == "raw-i32":
        return np.ascontiguousarray(ids, dtype="<i4").tobytes(), _SP.INSTANCE_IDS_ENCODING_RAW_I32
    lo, hi = (int(ids.min()), int(ids.max())) if ids.size else (-1, -1)
    top = 254 if encoding == "raw-u8" or (encoding in ("png", "auto") and hi <= 254) else 65534
    if lo < -1 or hi > top or not ids.size:
        if encoding == "auto":
            return np.ascontiguousarray(ids, dtype="<i4").tobytes(), _SP.INSTANCE_IDS_ENCODING_RAW_I32
        raise ValueError(f"instance_ids: ids span [{lo}, {hi}], {encoding} holds -1 (none) and 0..{top}")
    if encoding in _IDS_RAW:
        dtype, enc = _IDS_RAW[encoding]
        return np.ascontiguousarray(ids.astype(dtype)).tobytes(), enc   # -1 wraps to 255 / 65535
    values = ids.astype(np.uint8 if top == 254 else np.uint16)            # -1 wraps to 255 / 65535
    return greyscale_png(values), _SP.INSTANCE_IDS_ENCODING_PNG


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def greyscale_png(values: np.ndarray, level: int = 1) -> bytes:
    """[H, W] uint8 / uint16 -> an 8- / 16-bit greyscale PNG (colour type 0, no interlace, filter 0 "None"
    on every row, zlib ``level``): on 640x480 label images 2-9x faster than Pillow's PNG encoder at
    ``compress_level=1``, at 1.0-2.1x its bytes (a few KB more)."""
    h, w = values.shape
    bits = 8 if values.dtype == np.uint8 else 16
    rows = np.ascontiguousarray(values, dtype=np.uint8 if bits == 8 else ">u2").view(np.uint8).reshape(h, -1)
    scanlines = np.zeros((h, rows.shape[1] + 1), np.uint8)                # filter byte 0, then the row
    scanlines[:, 1:] = rows
    header = struct.pack(">IIBBBBB", w, h, bits, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", header)
            + _png_chunk(b"IDAT", zlib.compress(scanlines.tobytes(), level)) + _png_chunk(b"IEND", b""))


def encode_features(features: np.ndarray, dtype: str = "float32") -> tuple[bytes, int]:
    """[N, D] float features -> (bytes, ``SuppliedPerception.FeaturesEncoding``): "float32" (lossless) or
    "float16" (half the bytes; ~5e-4 relative error; values beyond +-65504 raise ValueError)."""
    if dtype == "float32":
        return np.ascontiguousarray(features, dtype="<f4").tobytes(), _SP.FEATURES_ENCODING_F32
    if dtype != "float16":
        raise ValueError(f"features_dtype: got {dtype!r}, expected float32 or float16")
    f32 = np.asarray(features, np.float32)
    if f32.size and np.isfinite(f32).all() and np.abs(f32).max() > np.finfo(np.float16).max:
        raise ValueError("instance_features: values beyond the float16 range (+-65504); send float32")
    return np.ascontiguousarray(f32, dtype="<f2").tobytes(), _SP.FEATURES_ENCODING_F16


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
    instance_ids_encoding: str = "auto",
    features_dtype: str = "float32",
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
        instance_ids_encoding: how the ids travel (:func:`encode_instance_ids`): "auto" (default: a PNG,
            lossless, when the ids fit 16 bits), "png", "raw-u8", "raw-u16" or "raw-i32" (the 0.1 wire).
        features_dtype: "float32" (default) or "float16" (half the bytes, lossy).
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
        feats = np.asarray(instance_features)
        ids_data, ids_enc = encode_instance_ids(instance_ids, instance_ids_encoding)
        feats_data, feats_enc = encode_features(feats, features_dtype)
        msg.perception.CopyFrom(pb.SuppliedPerception(
            instance_ids=ids_data, instance_ids_encoding=ids_enc, features=feats_data, features_encoding=feats_enc,
            num_instances=feats.shape[0], dim=feats.shape[1] if feats.ndim == 2 else 0,
            embedding_space=embedding_space,
        ))
    return msg
