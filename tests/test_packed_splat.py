"""The 16-byte packed splats the /viewer page reads (Spark's PackedSplats layout): the error of a round
trip against the float map is within the documented bounds, for every field."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from embodiedsplat.io.packed_splat import (LN_SCALE_MAX, LN_SCALE_MIN, MAX_ROTATION_ERROR_DEG, decode_quats,
                                           encode_quats, gaussians_to_packed, packed_origin, packed_to_arrays)


def random_view(m: int, seed: int = 0, centre=(0.0, 0.0, 0.0), side: float = 8.0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(m, 4))
    q[:4] = 0.0  # no rotation given: identity
    q[4:8, 1:] = 0.0  # pure w (either sign)
    q[4:6, 0] *= -1
    q[8:12, 0] = 0.0  # 180-degree turns
    scales = np.exp(rng.uniform(-9, 2, size=(m, 3)))
    scales[:4, 0] = [0.0, 1e-20, 1e-9, 1e5]  # flat, flat (< exp(-30)), below the range, above it
    colors = rng.uniform(-0.1, 1.1, size=(m, 3))  # outside [0, 1]: clipped like .splat
    means = np.asarray(centre) + rng.uniform(-side / 2, side / 2, size=(m, 3))
    return SimpleNamespace(means=means.astype(np.float32),
                           scales=scales.astype(np.float32), quats=q.astype(np.float32),
                           opacities=rng.uniform(0, 1, size=m).astype(np.float32), colors=colors.astype(np.float32))


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[M] angle of the rotation between unit quaternions a and b [M, 4] (q and -q are one rotation)."""
    return np.degrees(2 * np.arccos(np.clip(np.abs((a * b).sum(1)), 0, 1)))


@pytest.mark.parametrize("centre", [(0.0, 0.0, 0.0), (1000.0, -250.0, 3.0)])
def test_round_trip_error_is_bounded(centre):
    v = random_view(50_000, centre=centre)
    words, origin = gaussians_to_packed(v)
    assert words.shape == (50_000, 4) and words.dtype == np.dtype("<u4")
    a = packed_to_arrays(words, origin)
    # centres: float16 of the offset from the origin, half a step: 2^-11 of the offset (+ float16's tiniest)
    off = np.abs(v.means.astype(np.float64) - origin)
    err = np.abs(a["means"] - v.means)
    assert (err <= off * 2.0 ** -11 + 2.0 ** -25).all(), (err / np.maximum(off, 1e-9)).max()
    # far from the world origin the error stays that of the map's own size (the origin is its centre)
    assert err.max() <= 1.5 * 8 * 2.0 ** -11 and off.max() <= 1.5 * 8
    # scales: log-uniform bytes, half a step of (LN_SCALE_MAX - LN_SCALE_MIN) / 254 inside the range
    s = v.scales.astype(np.float64)
    inside = (s > np.exp(LN_SCALE_MIN)) & (s < np.exp(LN_SCALE_MAX))
    step = (LN_SCALE_MAX - LN_SCALE_MIN) / 254
    assert np.abs(np.log(a["scales"][inside] / s[inside])).max() <= step / 2 + 1e-6
    assert a["scales"][0, 0] == a["scales"][1, 0] == 0.0 and a["scales"][2, 0] == pytest.approx(np.exp(LN_SCALE_MIN))
    assert a["scales"][3, 0] == pytest.approx(np.exp(LN_SCALE_MAX))
    # colours and opacity: 8 bits of the clipped values
    assert np.abs(a["colors"] - np.clip(v.colors, 0, 1)).max() <= 0.5 / 255 + 1e-6
    assert np.abs(a["opacities"] - v.opacities).max() <= 0.5 / 255 + 1e-6
    # rotation: within the documented bound (a zero quaternion is the identity)
    q = v.quats.astype(np.float64)
    q[:4] = [1, 0, 0, 0]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    rot = rotation_error_deg(a["quats"], q)
    assert rot.max() <= MAX_ROTATION_ERROR_DEG, rot.max()
    assert np.median(rot) < 1.0


def test_spark_encoding_of_known_values():
    """Hand-computed words of Spark's encoder (setPackedSplat): an identity rotation, unit scale, etc."""
    v = SimpleNamespace(means=np.array([[1.0, -2.0, 0.5]], np.float32), scales=np.ones((1, 3), np.float32),
                        quats=np.array([[1.0, 0, 0, 0]], np.float32), opacities=np.array([1.0], np.float32),
                        colors=np.array([[1.0, 0.0, 0.5]], np.float32))
    (w,), origin = gaussians_to_packed(v, origin=np.zeros(3))
    assert w[0] == 255 | 0 << 8 | 128 << 16 | 255 << 24
    assert w[1] == 0x3C00 | 0xC000 << 16  # float16 1.0 and -2.0
    # octahedral axis (1, 0, 0): u = 255, v = round(127.5) = 128; angle 0
    assert w[2] == 0x3800 | 255 << 16 | 128 << 24
    # ln 1 = 0: round((0 + 12) * 254 / 21) + 1 = 146 per axis
    assert w[3] == 146 | 146 << 8 | 146 << 16 | 0 << 24
    # a half turn about z: axis (0, 0, 1) -> (u, v) = (128, 128), angle byte 255
    code = encode_quats(np.array([[0.0, 0.0, 0.0, 1.0]]))[0]
    assert code == 128 | 128 << 8 | 255 << 16
    np.testing.assert_allclose(np.abs(decode_quats(np.array([code]))[0]), [0, 0, 0, 1], atol=0.01)


def test_origin_is_stable_while_the_map_grows_in_its_cell():
    v = random_view(1000, side=5.0, centre=(0.3, -0.2, 1.0))
    o = packed_origin(v.means)
    assert o.tolist() == [0.0, 0.0, 0.0]  # 8 m grid, centre near 0
    grown = np.concatenate([v.means, np.array([[2.9, 0.0, 3.2]], np.float32)])
    assert packed_origin(grown).tolist() == o.tolist()
    far = v.means + np.float32(37.0)
    assert packed_origin(far).tolist() == [40.0, 40.0, 40.0]
    assert packed_origin(np.zeros((0, 3), np.float32)).tolist() == [0.0, 0.0, 0.0]
