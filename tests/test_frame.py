"""Frame validation: every bad input raises FrameError naming the field."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from embodiedsplat import Frame, FrameError, Intrinsics
from embodiedsplat.keyframes import KeyframeSelector, pose_distance

K = Intrinsics(100.0, 100.0, 31.5, 23.5)


def good(**kw):
    args = dict(rgb=np.zeros((48, 64, 3), np.uint8), depth=np.full((48, 64), 2.0, np.float32), intrinsics=K, pose=np.eye(4))
    args.update(kw)
    return args


@pytest.mark.parametrize(
    "change, field, words",
    [
        (dict(pose=np.full((4, 4), np.nan)), "pose", "NaN"),
        (dict(pose=np.diag([1.0, 2.0, 1.0, 1.0])), "pose", "orthonormal"),
        (dict(pose=np.diag([1.0, 1.0, -1.0, 1.0])), "pose", "determinant"),
        (dict(pose=np.eye(3)), "pose", "(4, 4)"),
        (dict(rgb=np.zeros((48, 64, 3), np.float32)), "rgb", "uint8"),
        (dict(rgb=np.zeros((48, 64), np.uint8)), "rgb", "(H, W, 3)"),
        (dict(depth=np.ones((40, 64), np.float32)), "depth", "(48, 64)"),
        (dict(depth=np.ones((48, 64), np.uint16)), "depth", "from_uint16_depth"),
        (dict(rgb=[[1, 2, 3]]), "rgb", "numpy array"),
        (dict(instance_ids=np.zeros((48, 64), np.int64)), "instance_features", "together"),
        (dict(instance_ids=np.full((48, 64), 3), instance_features=np.ones((3, 8), np.float32)), "instance_ids", "0..2"),
        (dict(instance_ids=np.full((48, 64), -2), instance_features=np.ones((3, 8), np.float32)), "instance_ids", "-1"),
        (dict(instance_ids=np.zeros((48, 64)), instance_features=np.ones((3, 8), np.float32)), "instance_ids", "integer"),
        (dict(instance_ids=np.zeros((48, 64), np.int64), instance_features=np.zeros((3, 8), np.float32)), "instance_features", "zero norm"),
        (dict(instance_ids=np.zeros((48, 64), np.int64), instance_features=np.full((1, 8), np.nan, np.float32)), "instance_features", "NaN"),
    ],
)
def test_bad_frames_raise_frame_error(change, field, words):
    with pytest.raises(FrameError, match=words) as info:
        Frame(**good(**change))
    assert info.value.field == field


def test_bad_intrinsics():
    with pytest.raises(FrameError) as info:
        Intrinsics(-1.0, 100.0, 1.0, 1.0)
    assert info.value.field == "intrinsics.fx"
    with pytest.raises(FrameError):
        Intrinsics(float("nan"), 100.0, 1.0, 1.0)


def test_uint16_depth_conversion_marks_holes():
    raw = np.array([[0, 1000, 65535], [2500, 1, 4000]], np.uint16)
    d = Frame.depth_from_uint16(raw, 1000.0)
    assert d.dtype == torch.float32
    torch.testing.assert_close(d, torch.tensor([[0.0, 1.0, 0.0], [2.5, 0.001, 4.0]]))
    f = Frame.from_uint16_depth(np.zeros((2, 3, 3), np.uint8), raw, K, np.eye(4), scale=5000.0)
    assert abs(float(f.depth[1, 0]) - 0.5) < 1e-7


def _pose(t=(0, 0, 0), angle=0.0):
    T = np.eye(4)
    c, s = np.cos(angle), np.sin(angle)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return torch.tensor(T)


def test_pose_distance_formula():
    # pure translation: |t|; pure rotation by a about z: sqrt(2/3 * (3 - (1 + 2 cos a)))
    assert abs(pose_distance(_pose(), _pose((0.3, 0.4, 0))) - 0.5) < 1e-12
    a = 0.3
    assert abs(pose_distance(_pose(), _pose(angle=a)) - np.sqrt(2 / 3 * (2 - 2 * np.cos(a)))) < 1e-12
    # relative: the same motion from another start gives the same distance
    base = _pose((1, 2, 3), 1.0)
    assert abs(pose_distance(base, base @ _pose((0.3, 0.4, 0))) - 0.5) < 1e-9


def test_keyframe_selector_threshold_and_warmup():
    sel = KeyframeSelector(0.1, warmup=2)
    decisions = []
    for x in [0.0, 0.01, 0.02, 0.05, 0.13, 0.2, 0.26]:
        p = _pose((x, 0, 0))
        k = sel.is_keyframe(p)
        sel.commit(p, k)
        decisions.append(k)
    # warm-up takes the first two; then 0.13 (0.12 from 0.01), 0.26 (0.13 from 0.13)
    assert decisions == [True, True, False, False, True, False, True]


def _translated(t):
    T = np.eye(4)
    T[:3, 3] = t
    return T


@pytest.mark.parametrize(
    "change, field, words",
    [
        (dict(pose=_translated([1e308, 0, 0])), "pose", "float32"),      # finite in float64 only
        (dict(pose=_translated([0, 2e4, 0])), "pose", "world bound"),    # beyond the default 1e4 m
        (dict(intrinsics=Intrinsics(1e-3, 100.0, 31.5, 23.5)), "intrinsics.fx", "focal length"),
        (dict(intrinsics=Intrinsics(100.0, 1e9, 31.5, 23.5)), "intrinsics.fy", "focal length"),
        (dict(intrinsics=Intrinsics(100.0, 100.0, 2e6, 23.5)), "intrinsics.cx", "principal point"),
        (dict(intrinsics=Intrinsics(100.0, 100.0, 31.5, -1e7)), "intrinsics.cy", "principal point"),
        (dict(instance_ids=np.zeros((48, 64), np.int64), instance_features=np.full((1, 8), 1e30, np.float32)),
         "instance_features", "norm"),
        (dict(instance_ids=np.zeros((48, 64), np.int64), instance_features=np.ones((1, 8), np.float32),
              embedding_space="s" * 257), "embedding_space", "256"),
    ],
)
def test_numbers_that_would_break_the_map_raise_frame_error(change, field, words):
    with pytest.raises(FrameError, match=words) as info:
        Frame(**good(**change))
    assert info.value.field == field


def test_world_bound_is_configurable_and_applies_per_axis():
    far = _translated([5e3, -9.9e3, 0])
    assert Frame(**good(pose=far)).pose[1, 3] == -9.9e3          # inside the default bound
    with pytest.raises(FrameError, match=r"\+-1000 m"):
        Frame(**good(pose=far), world_bound=1e3)
    f = Frame(**good(pose=_translated([2e4, 0, 0])), world_bound=1e5)
    ids, feats = np.zeros((48, 64), np.int64), np.ones((1, 8), np.float32)
    assert f.with_perception(ids, feats).world_bound == 1e5      # a copy keeps its bound


@pytest.mark.parametrize("value", [1e-300, 0.0, float("inf"), 1e39, True])
def test_intrinsics_must_be_positive_and_finite_in_float32(value):
    with pytest.raises(FrameError) as info:
        Intrinsics(value, 100.0, 1.0, 1.0)
    assert info.value.field == "intrinsics.fx"


@pytest.mark.parametrize("scale", [0.0, -1.0, 1e-9, 1e300, float("nan")])
def test_depth_scale_out_of_range(scale):
    with pytest.raises(FrameError) as info:
        Frame.depth_from_uint16(np.ones((2, 2), np.uint16), scale)
    assert info.value.field == "depth_scale"
