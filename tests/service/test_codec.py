"""Wire frame decoding: the values the engine's own conversions give, and errors naming the field."""

from __future__ import annotations

import io

import numpy as np
import pytest
from embodiedsplat_client import encode_frame
from embodiedsplat_server import codec
from PIL import Image

from embodiedsplat import Frame, FrameError


@pytest.mark.parametrize("scale", [1000.0, 5000.0, 1.0, 3.7])
def test_depth_metres_equal_the_engine_conversion(scale):
    rng = np.random.default_rng(int(scale))
    raw = rng.integers(0, 65536, (48, 64)).astype(np.uint16)
    raw[:3], raw[3:6] = 0, 65535                                   # holes
    got = codec._metres(raw, scale)
    want = Frame.depth_from_uint16(raw, scale).numpy()
    assert got.dtype == np.float32 and np.array_equal(got, want)


def test_png16_frame_decodes_to_the_stored_values():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)
    depth = rng.integers(0, 6000, (30, 40)).astype(np.uint16)
    png = io.BytesIO()
    Image.fromarray(depth).save(png, format="PNG")
    msg = encode_frame(pose=np.eye(4), intrinsics=(50, 50, 20, 15), color=rgb, depth=png.getvalue())
    frame = codec.decode_frame(msg)
    np.testing.assert_array_equal(frame.depth.numpy(), Frame.depth_from_uint16(depth, 1000.0).numpy())
    np.testing.assert_array_equal(frame.rgb.numpy(), rgb)


def test_truncated_png_names_the_field():
    depth = np.full((30, 40), 1500, np.uint16)
    png = io.BytesIO()
    Image.fromarray(depth).save(png, format="PNG")
    msg = encode_frame(pose=np.eye(4), intrinsics=(50, 50, 20, 15), color=np.zeros((30, 40, 3), np.uint8),
                       depth=png.getvalue()[:60])
    with pytest.raises(FrameError) as info:
        codec.decode_frame(msg)
    assert info.value.field == "depth.data"
