"""Wire frame (protobuf) -> validated engine :class:`~embodiedsplat.Frame`. Runs in the decode pool."""

from __future__ import annotations

import io

import numpy as np
import torch
from embodiedsplat_proto import ingest_pb2 as pb
from numba import njit
from PIL import Image

from embodiedsplat import Frame, FrameError, Intrinsics
from embodiedsplat.frame import DEFAULT_WORLD_BOUND_M, check_depth_scale, check_intrinsics, check_pose

from .errors import FrameTooLarge


def _check_size(field: str, w: int, h: int, max_pixels: int) -> None:
    if w * h > max_pixels:
        raise FrameTooLarge(field, f"{w}x{h} = {w * h} pixels exceeds the limit of {max_pixels}")


def _raw(field: str, data: bytes, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    need = int(np.prod(shape)) * np.dtype(dtype).itemsize
    if len(data) != need:
        raise FrameError(field, f"got {len(data)} bytes, expected {need} for shape {shape} {dtype}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _open(field: str, data: bytes, max_pixels: int) -> Image.Image:
    try:
        img = Image.open(io.BytesIO(data))
        _check_size(field, img.width, img.height, max_pixels)
        img.load()
    except FrameError:
        raise
    except Image.DecompressionBombError:  # Pillow's own guard fires on the header, before our check
        raise FrameTooLarge(field, f"the image header claims more than the limit of {max_pixels} pixels") from None
    except Image.UnidentifiedImageError:   # its message is a repr of our BytesIO: say what the bytes are not
        raise FrameError(field, f"{len(data)} bytes starting {data[:8].hex(' ')} are not a JPEG or PNG image") from None
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
        raise FrameError(field, f"cannot decode image ({exc})") from None
    return img


def decode_color(msg: pb.ColorImage, max_pixels: int) -> np.ndarray:
    """[H, W, 3] uint8."""
    if not msg.data:
        raise FrameError("color.data", "empty, expected JPEG / PNG bytes or raw RGB")
    if msg.encoding == pb.ColorImage.ENCODING_RAW_RGB8:
        if msg.width <= 0 or msg.height <= 0:
            raise FrameError("color.width", "ENCODING_RAW_RGB8 needs width and height > 0")
        _check_size("color", msg.width, msg.height, max_pixels)
        return _raw("color.data", msg.data, "u1", (msg.height, msg.width, 3))
    img = _open("color.data", msg.data, max_pixels)
    if img.mode != "RGB":
        img = img.convert("RGB")
    rgb = np.asarray(img)
    if (msg.width and msg.width != rgb.shape[1]) or (msg.height and msg.height != rgb.shape[0]):
        raise FrameError("color", f"decoded {rgb.shape[1]}x{rgb.shape[0]}, header says {msg.width}x{msg.height}")
    return rgb


def decode_depth(msg: pb.DepthImage, max_pixels: int) -> np.ndarray:
    """[H, W] float32 metres."""
    if not msg.data:
        raise FrameError("depth.data", "empty, expected 16-bit PNG bytes or raw uint16 / float32")
    if msg.scale != 0:   # 0 = the encoding's default
        check_depth_scale(msg.scale, "depth.scale")
    if msg.encoding in (pb.DepthImage.ENCODING_RAW_U16, pb.DepthImage.ENCODING_RAW_F32):
        if msg.width <= 0 or msg.height <= 0:
            raise FrameError("depth.width", "raw depth needs width and height > 0")
        _check_size("depth", msg.width, msg.height, max_pixels)
        if msg.encoding == pb.DepthImage.ENCODING_RAW_F32:
            d = _raw("depth.data", msg.data, "<f4", (msg.height, msg.width))
            out = d / np.float32(msg.scale or 1.0)
            return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
        raw = _raw("depth.data", msg.data, "<u2", (msg.height, msg.width))
    else:
        img = _open("depth.data", msg.data, max_pixels)
        if img.mode not in ("I;16", "I;16B", "I", "L"):
            raise FrameError("depth.data", f"PNG mode {img.mode}, expected a 16-bit greyscale PNG")
        raw = np.asarray(img)
    return _metres(raw, msg.scale or 1000.0)


def _metres(raw: np.ndarray, scale: float) -> np.ndarray:
    """[H, W] uint16 sensor units -> [H, W] float32 metres; 0 and 65535 are holes. The same values as
    ``Frame.depth_from_uint16`` (float64 division, then float32), in one compiled pass without the
    temporaries (~5x less time, and less memory traffic while other frames decode)."""
    raw = np.ascontiguousarray(raw.astype(np.uint16, copy=False))
    out = np.empty(raw.shape, np.float32)
    _metres_kernel(raw.reshape(-1), float(scale), out.reshape(-1))
    return out


@njit(cache=True, nogil=True)
def _metres_kernel(raw, scale, out):  # pragma: no cover - compiled
    for i in range(raw.shape[0]):
        v = raw[i]
        out[i] = np.float32(0.0) if (v == 0 or v == 65535) else np.float32(np.float64(v) / scale)


_SP = pb.SuppliedPerception
_IDS_DTYPE = {_SP.INSTANCE_IDS_ENCODING_RAW_U8: "u1", _SP.INSTANCE_IDS_ENCODING_RAW_U16: "<u2"}
_PNG_IDS = {8: np.uint8, 16: np.uint16}   # a greyscale PNG's bit depth -> its values' dtype
_FEATURES_DTYPE = {_SP.FEATURES_ENCODING_UNSPECIFIED: "<f4", _SP.FEATURES_ENCODING_F32: "<f4",
                   _SP.FEATURES_ENCODING_F16: "<f2"}


def _enum_name(enum, value: int) -> str:
    return enum.Name(value) if value in enum.values() else str(value)


def decode_perception(p: pb.SuppliedPerception, shape: tuple[int, int], max_pixels: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Supplied perception -> (ids [H, W] int32 with -1 = none, features [num_instances, dim] float32), in the
    encodings the message names (``instance_ids_encoding``, ``features_encoding``); ``shape`` is the colour's
    (H, W). Raises FrameError naming the wire field: a wrong size, an unknown encoding, a PNG that is not an
    8- or 16-bit greyscale image, an id that is neither "none" nor below ``num_instances``."""
    if p.num_instances < 0 or p.dim <= 0:
        raise FrameError("perception.dim", f"got num_instances={p.num_instances}, dim={p.dim}, expected dim > 0")
    dtype = _FEATURES_DTYPE.get(p.features_encoding)
    if dtype is None:
        raise FrameError("perception.features_encoding", f"got {p.features_encoding}, expected one of "
                         f"{', '.join(_SP.FeaturesEncoding.keys())}")
    feats = _raw("perception.features", p.features, dtype, (p.num_instances, p.dim)).astype(np.float32, copy=False)
    return _instance_ids(p, shape, max_pixels), feats


def _instance_ids(p: pb.SuppliedPerception, shape: tuple[int, int], max_pixels: int) -> np.ndarray:
    field, enc = "perception.instance_ids", p.instance_ids_encoding
    if enc in (_SP.INSTANCE_IDS_ENCODING_UNSPECIFIED, _SP.INSTANCE_IDS_ENCODING_RAW_I32):
        return _raw(field, p.instance_ids, "<i4", shape)   # range checked by the engine's Frame
    if enc in _IDS_DTYPE:
        raw = _raw(field, p.instance_ids, _IDS_DTYPE[enc], shape)
    elif enc == _SP.INSTANCE_IDS_ENCODING_PNG:
        raw = _png_ids(p.instance_ids, shape, max_pixels)
    else:
        raise FrameError("perception.instance_ids_encoding", f"got {enc}, expected one of "
                         f"{', '.join(_SP.InstanceIdsEncoding.keys())}")
    none = np.iinfo(raw.dtype).max
    ids = raw.astype(np.int32)
    ids[raw == none] = -1
    hi = int(ids.max()) if ids.size else -1
    if hi >= p.num_instances:
        raise FrameError(field, f"holds id {hi} ({_enum_name(_SP.InstanceIdsEncoding, enc)}), expected {none} (none) "
                         f"or 0..{p.num_instances - 1} for num_instances={p.num_instances}")
    return ids


def _png_ids(data: bytes, shape: tuple[int, int], max_pixels: int) -> np.ndarray:
    """[H, W] uint8 / uint16 values of an 8- / 16-bit greyscale PNG of size ``shape``."""
    field = "perception.instance_ids"
    if len(data) < 26 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        raise FrameError(field, f"{len(data)} bytes starting {data[:8].hex(' ')} are not a PNG image "
                         "(INSTANCE_IDS_ENCODING_PNG)")
    bits, colour_type = data[24], data[25]
    if colour_type != 0 or bits not in _PNG_IDS:
        raise FrameError(field, f"PNG of colour type {colour_type}, {bits}-bit, expected an 8- or 16-bit greyscale "
                         "PNG (colour type 0)")
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if (h, w) != tuple(shape):   # before decoding anything
        raise FrameError(field, f"PNG of {w}x{h}, expected the colour's {shape[1]}x{shape[0]}")
    img = _open(field, data, max_pixels)
    return np.asarray(img).astype(_PNG_IDS[bits], copy=False)   # "L" -> uint8, "I;16" (or "I") -> uint16


def decode_frame(msg: pb.Frame, max_pixels: int = 4096 * 4096, world_bound: float = DEFAULT_WORLD_BOUND_M) -> Frame:
    """Decode and validate one wire frame; raises FrameError naming the field."""
    if not msg.HasField("intrinsics"):
        raise FrameError("intrinsics", "missing")
    if len(msg.pose) != 16:
        raise FrameError("pose", f"got {len(msg.pose)} values, expected 16 (4x4 row-major)")
    if not msg.HasField("color"):
        raise FrameError("color", "missing")
    rgb = decode_color(msg.color, max_pixels)
    # no depth: a colour-only frame, given depth by the session's depth source (mvs)
    depth = decode_depth(msg.depth, max_pixels) if msg.HasField("depth") else None
    if depth is not None and depth.shape != rgb.shape[:2]:
        raise FrameError(
            "depth", f"size {depth.shape[1]}x{depth.shape[0]} does not match colour {rgb.shape[1]}x{rgb.shape[0]}"
        )
    k = msg.intrinsics
    intr = Intrinsics(k.fx, k.fy, k.cx, k.cy)
    pose = np.asarray(msg.pose, dtype=np.float64).reshape(4, 4)
    ids = feats = space = None
    if msg.HasField("perception"):
        ids, feats = decode_perception(msg.perception, rgb.shape[:2], max_pixels)
        space = msg.perception.embedding_space or None
    if not np.isfinite(msg.timestamp_s):   # the engine would name its own field, "timestamp"
        raise FrameError("timestamp_s", f"got {msg.timestamp_s!r}, expected a finite number of seconds")
    return Frame(rgb, depth, intr, pose, msg.timestamp_s, ids, feats, space, world_bound=world_bound)


def frame_pose(msg: pb.Frame, world_bound: float = DEFAULT_WORLD_BOUND_M) -> torch.Tensor | None:
    """The validated pose of a wire frame ([4, 4] float64, as :func:`decode_frame` makes it), from the
    message header alone (no image is decoded), for the keyframe test before decoding.

    None when the frame is malformed in a way the header shows (a field missing, a bad pose or
    intrinsics): :func:`decode_frame` then runs and names the problem, as for any frame.
    """
    if not (msg.HasField("intrinsics") and msg.HasField("color") and msg.HasField("depth")) or len(msg.pose) != 16:
        return None
    k = msg.intrinsics
    try:
        check_intrinsics(Intrinsics(k.fx, k.fy, k.cx, k.cy))
        return check_pose(np.asarray(msg.pose, dtype=np.float64).reshape(4, 4), world_bound=world_bound)
    except FrameError:
        return None


_PAYLOAD_FIELDS = {"color": ("data",), "depth": ("data",), "perception": ("instance_ids", "features")}


def header_record(msg: pb.Frame) -> bytes:
    """The frame log record of a frame that the keyframe test skipped: its message without the image and
    perception bytes (``color.data``, ``depth.data``, ``perception.instance_ids`` / ``features``; every
    other field kept, so :func:`frame_pose` reads the same pose from it). Replaying it needs only that
    pose (:func:`record_pose`); a 7-Scenes frame with supplied perception logs ~0.2 KB instead of
    ~128 KB (PNG ids) or 1.37 MB (raw int32 ids)."""
    out = pb.Frame(session_id=msg.session_id, seq=msg.seq, timestamp_s=msg.timestamp_s, pose=msg.pose)
    if msg.HasField("intrinsics"):
        out.intrinsics.CopyFrom(msg.intrinsics)
    for name, left_out in _PAYLOAD_FIELDS.items():
        if not msg.HasField(name):
            continue
        src, dst = getattr(msg, name), getattr(out, name)
        dst.SetInParent()
        for f in src.DESCRIPTOR.fields:   # scalars only (no repeated or message fields in these three)
            if f.name not in left_out:
                setattr(dst, f.name, getattr(src, f.name))
    return out.SerializeToString()


def record_pose(data: bytes, world_bound: float = DEFAULT_WORLD_BOUND_M) -> torch.Tensor | None:
    """:func:`frame_pose` of a frame log record (None when it is not a Frame message or the header shows
    no valid pose): recovery runs the keyframe test on it first, as the live session did, and decodes
    only the frames that test keeps."""
    from google.protobuf.message import DecodeError

    try:
        msg = pb.Frame.FromString(data)
    except DecodeError:
        return None
    return frame_pose(msg, world_bound)


def decode_record(data: bytes, max_pixels: int = 4096 * 4096, world_bound: float = DEFAULT_WORLD_BOUND_M) -> Frame:
    """A frame log record (a Frame message's bytes as received) -> validated engine frame (recovery)."""
    from google.protobuf.message import DecodeError

    try:
        msg = pb.Frame.FromString(data)
    except DecodeError as exc:
        raise FrameError("frame", f"not a Frame message ({exc})") from None
    return decode_frame(msg, max_pixels, world_bound)
