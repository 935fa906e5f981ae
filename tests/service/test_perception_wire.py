"""Compact wire encodings of supplied perception (issue 15): ``SuppliedPerception.instance_ids_encoding``
(raw int32 as in 0.1, raw uint8 / uint16, an 8- / 16-bit greyscale PNG) and ``features_encoding`` (float32,
float16). Every ids encoding round-trips exactly, a bad one is refused naming its field, and a frame log that
mixes 0.1 records (raw int32) with compact ones replays into the same map."""

from __future__ import annotations

import io
import shutil

import grpc
import numpy as np
import pytest
from durability_helpers import state_diff
from embodiedsplat_client import Client, encode_frame, field_violations, iter_dataset, pb
from embodiedsplat_client.wire import encode_features, encode_instance_ids
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.codec import decode_frame, decode_record
from embodiedsplat_server.framelog import read_log
from PIL import Image
from svc_helpers import SPACE, D, quadrant_perception, settings, small_frame

from embodiedsplat import FrameError

SP = pb.SuppliedPerception
H, W = 24, 32
ENCODED_AS = {"raw-i32": SP.INSTANCE_IDS_ENCODING_RAW_I32, "raw-u8": SP.INSTANCE_IDS_ENCODING_RAW_U8,
              "raw-u16": SP.INSTANCE_IDS_ENCODING_RAW_U16, "png": SP.INSTANCE_IDS_ENCODING_PNG}


def test_the_encoding_numbers_are_the_documented_ones():
    """Frame logs keep these numbers: they never change meaning (new encodings take new numbers)."""
    assert {v.name: v.number for v in SP.InstanceIdsEncoding.DESCRIPTOR.values} == {
        "INSTANCE_IDS_ENCODING_UNSPECIFIED": 0, "INSTANCE_IDS_ENCODING_RAW_I32": 1, "INSTANCE_IDS_ENCODING_RAW_U8": 2,
        "INSTANCE_IDS_ENCODING_RAW_U16": 3, "INSTANCE_IDS_ENCODING_PNG": 4}
    assert {v.name: v.number for v in SP.FeaturesEncoding.DESCRIPTOR.values} == {
        "FEATURES_ENCODING_UNSPECIFIED": 0, "FEATURES_ENCODING_F32": 1, "FEATURES_ENCODING_F16": 2}
    assert {f.name: f.number for f in SP.DESCRIPTOR.fields if f.number > 5} == {
        "instance_ids_encoding": 6, "features_encoding": 7}


def _frame(ids, feats, **kw) -> pb.Frame:
    rng = np.random.default_rng(0)
    return encode_frame(pose=np.eye(4), intrinsics=(30, 30, W / 2, H / 2),
                        color=rng.integers(0, 255, (H, W, 3), dtype=np.uint8),
                        depth=np.full((H, W), 1500, np.uint16), instance_ids=ids, instance_features=feats, **kw)


def _features(m: int, rng) -> np.ndarray:
    return (rng.standard_normal((m, 6)) + 0.5).astype(np.float32)   # [m, 6], no zero rows


def _decoded(msg: pb.Frame):
    """Through the wire bytes, as the server reads them."""
    return decode_frame(pb.Frame.FromString(msg.SerializeToString()))


@pytest.mark.parametrize("encoding,num_instances", [
    (e, m) for e in ("auto", "raw-i32", "raw-u8", "raw-u16", "png") for m in (1, 7, 254, 255, 300, 65535)
    if m <= {"raw-u8": 255}.get(e, 65535)])   # uint8 holds ids 0..254
def test_every_encoding_round_trips_random_ids(encoding, num_instances):
    rng = np.random.default_rng(num_instances)
    ids = rng.integers(-1, num_instances, (H, W))                 # [H, W] int64, -1 = none
    ids.flat[:2] = -1, num_instances - 1                          # both ends present
    feats = _features(num_instances, rng)
    msg = _frame(ids, feats, instance_ids_encoding=encoding)
    frame = _decoded(msg)
    assert np.array_equal(frame.instance_ids.numpy(), ids)
    assert np.array_equal(frame.instance_features.numpy(), feats)
    want = ENCODED_AS.get(encoding, SP.INSTANCE_IDS_ENCODING_PNG)
    assert msg.perception.instance_ids_encoding == want
    if want == SP.INSTANCE_IDS_ENCODING_PNG:   # 8-bit while the ids fit it (255 = none), else 16-bit
        assert msg.perception.instance_ids[24] == (8 if num_instances <= 255 else 16)


def test_auto_is_a_png_when_the_ids_fit_16_bits_and_raw_int32_otherwise():
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:480, 0:640]
    blocks = (yy // 80) * 8 + xx // 80                             # [480, 640] 48 segments, as a segmenter gives
    data, enc = encode_instance_ids(blocks)
    assert enc == SP.INSTANCE_IDS_ENCODING_PNG and len(data) < 640 * 480 // 20
    big = rng.integers(-1, 70_000, (H, W))
    data, enc = encode_instance_ids(big)
    assert enc == SP.INSTANCE_IDS_ENCODING_RAW_I32
    assert np.array_equal(_decoded(_frame(big, _features(70_000, rng))).instance_ids.numpy(), big)
    data, enc = encode_instance_ids(np.full((H, W), -2))           # not an id: sent as is, the server names it
    assert enc == SP.INSTANCE_IDS_ENCODING_RAW_I32


@pytest.mark.parametrize("encoding,ids", [("raw-u8", 255), ("raw-u16", 65535), ("png", 65535), ("raw-u8", -2)])
def test_the_client_refuses_ids_an_explicit_encoding_cannot_hold(encoding, ids):
    with pytest.raises(ValueError, match="instance_ids: ids span"):
        encode_instance_ids(np.full((H, W), ids), encoding)
    with pytest.raises(ValueError, match="instance_ids_encoding"):
        encode_instance_ids(np.zeros((H, W), int), "zip")


def test_float16_features_halve_the_bytes_within_float16_rounding():
    rng = np.random.default_rng(2)
    feats = _features(5, rng)
    ids = rng.integers(-1, 5, (H, W))
    msg = _frame(ids, feats, features_dtype="float16")
    assert msg.perception.features_encoding == SP.FEATURES_ENCODING_F16 and len(msg.perception.features) == 5 * 6 * 2
    got = _decoded(msg).instance_features.numpy()
    assert got.dtype == np.float32 and np.array_equal(got, feats.astype(np.float16).astype(np.float32))
    assert np.abs(got - feats).max() <= 1e-3 * np.abs(feats).max()
    with pytest.raises(ValueError, match="float16 range"):
        encode_features(np.array([[1e5, 1.0]], np.float32), "float16")


def _png(values: np.ndarray, mode: str | None = None) -> bytes:
    buf = io.BytesIO()
    (Image.fromarray(values) if mode is None else Image.fromarray(values).convert(mode)).save(buf, format="PNG")
    return buf.getvalue()


def _corrupt_png(shape) -> bytes:
    """A PNG whose compressed rows are garbage (their chunk's CRC fails)."""
    data = bytearray(_png(np.arange(shape[0] * shape[1], dtype=np.uint8).reshape(shape)))
    start = data.index(b"IDAT") + 4
    data[start:start + 8] = b"\xde\xad\xbe\xef" * 2
    return bytes(data)


def _bad(mutate) -> FrameError:
    rng = np.random.default_rng(3)
    msg = _frame(rng.integers(-1, 4, (H, W)), _features(4, rng), instance_ids_encoding="raw-u8")
    mutate(msg.perception)
    with pytest.raises(FrameError) as err:
        _decoded(msg)
    return err.value


def _set(**fields):
    return lambda p: [setattr(p, k, v) for k, v in fields.items()]


@pytest.mark.parametrize("name,mutate,field,says", [
    ("u8 one byte short", lambda p: setattr(p, "instance_ids", p.instance_ids[:-1]), "perception.instance_ids",
     f"got {H * W - 1} bytes, expected {H * W}"),
    ("u16 of u8 bytes", _set(instance_ids_encoding=SP.INSTANCE_IDS_ENCODING_RAW_U16), "perception.instance_ids",
     f"expected {H * W * 2}"),
    ("i32 of u8 bytes", _set(instance_ids_encoding=SP.INSTANCE_IDS_ENCODING_RAW_I32), "perception.instance_ids",
     f"expected {H * W * 4}"),
    ("u8 id 4 of 4", _set(instance_ids=bytes([4]) * (H * W)), "perception.instance_ids",
     "holds id 4 (INSTANCE_IDS_ENCODING_RAW_U8), expected 255 (none) or 0..3 for num_instances=4"),
    ("u16 id 900 of 4", _set(instance_ids=np.full((H, W), 900, "<u2").tobytes(),
                             instance_ids_encoding=SP.INSTANCE_IDS_ENCODING_RAW_U16), "perception.instance_ids",
     "holds id 900 (INSTANCE_IDS_ENCODING_RAW_U16), expected 65535 (none) or 0..3"),
    ("png id 9 of 4", _set(instance_ids=_png(np.full((H, W), 9, np.uint8)),
                           instance_ids_encoding=SP.INSTANCE_IDS_ENCODING_PNG), "perception.instance_ids",
     "holds id 9 (INSTANCE_IDS_ENCODING_PNG), expected 255 (none) or 0..3"),
    ("png 16-bit id 300 of 4", _set(instance_ids=_png(np.full((H, W), 300, np.uint16)),
                                    instance_ids_encoding=SP.INSTANCE_IDS_ENCODING_PNG), "perception.instance_ids",
     "expected 65535 (none) or 0..3"),
    ("truncated png", _set(instance_ids=_png(np.arange(H * W, dtype=np.uint8).reshape(H, W) % 4)[:-30],
                           instance_ids_encoding=SP.INSTANCE_IDS_ENCODING_PNG), "perception.instance_ids",
     "cannot decode image"),
    ("corrupt png", _set(instance_ids=_corrupt_png((H, W)), instance_ids_encoding=SP.INSTANCE_IDS_ENCODING_PNG),
     "perception.instance_ids", "cannot decode image"),
    ("not a png", _set(instance_ids_encoding=SP.INSTANCE_IDS_ENCODING_PNG), "perception.instance_ids",
     "are not a PNG image"),
    ("png of the wrong size", _set(instance_ids=_png(np.zeros((H, W + 1), np.uint8)),
                                   instance_ids_encoding=SP.INSTANCE_IDS_ENCODING_PNG), "perception.instance_ids",
     f"PNG of {W + 1}x{H}, expected the colour's {W}x{H}"),
    ("rgb png", _set(instance_ids=_png(np.zeros((H, W), np.uint8), "RGB"),
                     instance_ids_encoding=SP.INSTANCE_IDS_ENCODING_PNG), "perception.instance_ids",
     "colour type 2, 8-bit, expected an 8- or 16-bit greyscale PNG"),
    ("unknown ids encoding", _set(instance_ids_encoding=9), "perception.instance_ids_encoding",
     "got 9, expected one of INSTANCE_IDS_ENCODING_UNSPECIFIED"),
    ("unknown features encoding", _set(features_encoding=7), "perception.features_encoding",
     "got 7, expected one of FEATURES_ENCODING_UNSPECIFIED"),
    ("f16 of f32 bytes", _set(features_encoding=SP.FEATURES_ENCODING_F16), "perception.features",
     f"got {4 * 6 * 4} bytes, expected {4 * 6 * 2}"),
])
def test_a_bad_encoding_is_refused_naming_its_field(name, mutate, field, says):
    err = _bad(mutate)
    assert err.field == field and says in str(err), (name, err)


def _grpc_frame(seq: int, sid: str, ids_bytes: bytes | None = None) -> pb.Frame:
    f = small_frame(seq)
    f.session_id = sid
    assert f.perception.instance_ids_encoding == SP.INSTANCE_IDS_ENCODING_PNG   # the client's default
    if ids_bytes is not None:
        f.perception.instance_ids = ids_bytes
    return f


def test_the_service_rejects_a_bad_png_keyframe_and_the_stream_goes_on(tmp_path):
    corrupt = _corrupt_png((16, 16))
    with ServiceThread(settings(tmp_path)) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session("wire")
        far = np.eye(4)
        far[0, 3] = 3.0    # far from frame 0: a keyframe, so decoded
        frames = [_grpc_frame(0, "wire", corrupt), _grpc_frame(1, "wire"), small_frame(2, pose=far)]
        frames[2].session_id = "wire"
        acks = s.stream(frames).acks
        assert [a.status for a in acks] == [pb.FrameAck.STATUS_REJECTED, pb.FrameAck.STATUS_APPLIED,
                                            pb.FrameAck.STATUS_APPLIED]
        assert (acks[0].code, acks[0].field) == (grpc.StatusCode.INVALID_ARGUMENT.value[0], "perception.instance_ids")
        assert "cannot decode image" in acks[0].error
        farther = np.eye(4)
        farther[0, 3] = 6.0
        bad = _grpc_frame(3, "wire", _png(np.full((16, 16), 5, np.uint8)))   # id 5 of 1 instance
        bad.pose[:] = farther.reshape(-1).tolist()
        with pytest.raises(grpc.RpcError) as err:   # AddFrame: INVALID_ARGUMENT with the field violation
            s.add_frame(bad)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        (field, says), = field_violations(err.value)
        assert field == "perception.instance_ids" and "holds id 5 (INSTANCE_IDS_ENCODING_PNG)" in says
        assert svc.manager.get("wire").info()["frames_processed"] >= 2


def test_a_log_mixing_0_1_records_and_compact_ones_replays_into_the_same_map(tmp_path, redkitchen_dir):
    """Frames logged raw int32 (as 0.1 clients send), uint8, uint16, PNG and float16 features, in turn;
    what kill -9 leaves recovers into the live map, frame for frame."""
    encodings = ["raw-i32", "png", "raw-u8", "raw-u16", "png"]   # by seq % 5: the keyframes get each
    frames = []
    for msg in iter_dataset(redkitchen_dir, limit=80):
        ids, feats = quadrant_perception(msg.seq)
        old_client = msg.seq % 10 == 0
        data, enc = encode_instance_ids(ids, "raw-i32" if old_client else encodings[msg.seq % 5])
        fdata, fenc = encode_features(feats, "float16" if msg.seq % 3 == 1 and not old_client else "float32")
        msg.perception.CopyFrom(SP(instance_ids=data, instance_ids_encoding=enc, features=fdata, features_encoding=fenc,
                                   num_instances=4, dim=D, embedding_space=SPACE))
        if old_client:   # as a 0.1 client sends it (raw int32, float32): no encoding fields
            msg.perception.ClearField("instance_ids_encoding")
            msg.perception.ClearField("features_encoding")
        msg.session_id = "mixed"
        frames.append(msg)
    st = settings(tmp_path / "a", snapshot_every_s=0, snapshot_every_keyframes=0)
    with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url) as c:
        acks = c.create_session("mixed").stream(frames).acks
        assert len(acks) == len(frames) and all(a.durable for a in acks) and not any(
            a.status == pb.FrameAck.STATUS_REJECTED for a in acks)
        live = svc.manager.get("mixed")
        state, info = live.mapper.state_dict(), live.info()
        shutil.copytree(tmp_path / "a", tmp_path / "b")
    keyframes = {a.seq for a in acks if a.status == pb.FrameAck.STATUS_APPLIED}
    replay = read_log(tmp_path / "b" / "sessions" / "mixed" / "log", -1, 1 << 26)
    logged = dict(replay.records)
    assert set(logged) == set(range(len(frames)))
    mapped = {(p.instance_ids_encoding, p.features_encoding) for p in (pb.Frame.FromString(logged[s]).perception
                                                                      for s in keyframes)}
    assert {i for i, _ in mapped} >= {SP.INSTANCE_IDS_ENCODING_UNSPECIFIED, SP.INSTANCE_IDS_ENCODING_RAW_U8,
                                      SP.INSTANCE_IDS_ENCODING_RAW_U16, SP.INSTANCE_IDS_ENCODING_PNG}, mapped
    assert {f for _, f in mapped} == set(SP.FeaturesEncoding.values()), mapped   # 0.1, float32, float16
    assert pb.Frame.FromString(logged[1]).perception.instance_ids == frames[1].perception.instance_ids   # as sent
    assert len(logged[1]) < len(logged[0]) // 5                    # the PNG record against the raw int32 one
    for seq in keyframes:   # what recovery decodes is the frame the live session decoded
        assert np.array_equal(decode_record(logged[seq]).instance_ids.numpy(), quadrant_perception(seq)[0])
    with ServiceThread(settings(tmp_path / "b", snapshot_on_shutdown=False)) as svc:
        s = svc.manager.get("mixed")
        restored, rinfo = s.mapper.state_dict(), s.info()
    assert state_diff(state, restored) == []
    assert rinfo["recovery"]["replayed"] == len(frames) and rinfo["recovery"]["replay_rejected"] == 0
    assert rinfo["keyframes"] == info["keyframes"]
