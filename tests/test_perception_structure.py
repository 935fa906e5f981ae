"""The geometric structure prior: floor / wall / table top on a ray-cast box room, with gravity given
or estimated, in a tilted world frame; and its inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from embodiedsplat.errors import ConfigError
from embodiedsplat.frame import Frame, Intrinsics
from embodiedsplat.perception.segmentation import compact_labels
from embodiedsplat.perception.structure import STRUCTURE_CLASSES, StructurePrior, check_gravity

ROOM = 2.0  # half-size (m) of the square room; walls at x, y = +-ROOM
CEILING = 2.6
TABLE = (-0.6, 0.6, 0.3, 1.1, 0.75)  # x0, x1, y0, y1, top height (m)


def _look(eye, target) -> np.ndarray:
    """Camera-to-world [4, 4] (OpenCV axes) at ``eye`` looking at ``target``, world z up."""
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    T = np.eye(4)
    T[:3, :3] = np.stack([r, d, f], 1)
    T[:3, 3] = eye
    return T


def box_room(T: np.ndarray, W: int = 192, H: int = 144, fpx: float = 150.0):
    """Ray-cast depth [H, W], ground-truth class per pixel ("floor", "wall", "ceiling", "table") and
    plane id per pixel (one id per wall / floor / ceiling / table top: the segments)."""
    K = Intrinsics(fpx, fpx, (W - 1) / 2, (H - 1) / 2)
    u, v = np.meshgrid((np.arange(W) - K.cx) / fpx, (np.arange(H) - K.cy) / fpx)
    dirs_c = np.stack([u, v, np.ones_like(u)], -1)  # camera rays with z = 1
    d = dirs_c @ T[:3, :3].T
    o = T[:3, 3]
    best = np.full((H, W), np.inf)
    cls = np.full((H, W), "", dtype=object)
    plane = np.full((H, W), -1, dtype=np.int64)
    count = [0]

    def hit(axis, value, name, inside=None):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (value - o[axis]) / d[..., axis]
        p = o + t[..., None] * d
        ok = (t > 1e-6) & (t < best)
        if inside is not None:
            ok &= inside(p)
        best[ok] = t[ok]
        cls[ok] = name
        plane[ok] = count[0]
        count[0] += 1

    hit(2, 0.0, "floor")
    hit(2, CEILING, "ceiling")
    for axis in (0, 1):
        for s in (-ROOM, ROOM):
            hit(axis, s, "wall")
    x0, x1, y0, y1, top = TABLE
    # the table top only, seen from above (the camera is higher)
    hit(2, top, "table", lambda p: (p[..., 0] > x0) & (p[..., 0] < x1) & (p[..., 1] > y0) & (p[..., 1] < y1))
    depth = best.astype(np.float32)  # z-depth equals t because the camera rays have unit z
    return depth, cls, plane, K


def _rotation(seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _label_image(prior, frame, planes):
    # the segments are the ray-cast planes: this tests the prior, not the segmenter (which merges a
    # noiseless floor-wall corner far from the camera, where its crease angles have grown)
    ids = torch.from_numpy(compact_labels(planes))
    lab = prior.label(frame, ids)
    a = ids.numpy()
    per_pixel = np.where(a >= 0, lab.label.numpy()[np.maximum(a, 0)], -1)
    return per_pixel, lab


@pytest.mark.parametrize("gravity_given", [True, False])
@pytest.mark.parametrize("seed", [0, 1])
def test_box_room_floor_wall_and_table_top(gravity_given, seed):
    R = _rotation(seed)  # the whole world is rotated: "up" is not any coordinate axis
    world = np.eye(4)
    world[:3, :3] = R
    prior = StructurePrior(gravity=(R @ [0.0, 0.0, -1.0]).tolist() if gravity_given else None)
    rng = np.random.default_rng(seed)
    views = [((-1.2, -1.6, 1.45), (0.2, 0.9, 0.5)), ((1.3, -1.5, 1.35), (-0.3, 0.8, 0.6)),
             ((0.0, -1.7, 1.5), (0.0, 0.6, 0.7))]
    for eye, target in views:
        T_room = _look(np.array(eye), target)
        depth, gt, planes, K = box_room(T_room)  # ray-cast in the room's frame, posed in the rotated world
        T = world @ T_room
        depth = depth + rng.normal(0.0, 0.002, depth.shape).astype(np.float32)  # sensor-like noise
        rgb = np.full(depth.shape + (3,), 128, np.uint8)
        per_pixel, lab = _label_image(prior, Frame(rgb, depth, K, T), planes)
        for name in ("floor", "wall", "table"):
            m = gt == name
            assert m.sum() > 200, name
            acc = float((per_pixel[m] == STRUCTURE_CLASSES.index(name)).mean())
            assert acc > 0.85, (name, acc, eye)
        # nothing is given a class it does not have: at most a sliver at the borders is mislabelled
        wrong = (per_pixel >= 0) & (np.array(STRUCTURE_CLASSES, dtype=object)[np.maximum(per_pixel, 0)] != gt)
        assert wrong.mean() < 0.03
    # the floor height is found (in the rotated frame, along "up")
    assert lab.floor_height == pytest.approx(0.0, abs=0.03)
    assert float(np.dot(lab.up, R @ [0.0, 0.0, 1.0])) > math.cos(math.radians(3))


def test_features_are_class_text_rows_and_unlabelled_rows_are_zero():
    emb = torch.nn.functional.normalize(torch.randn(len(STRUCTURE_CLASSES), 8, dtype=torch.float64), dim=1)
    prior = StructurePrior(class_embeddings=emb.float(), gravity=(0, 0, -1))
    T = _look(np.array([-1.2, -1.6, 1.45]), (0.2, 0.9, 0.5))
    depth, gt, planes, K = box_room(T)
    # a clutter patch (a bumpy, non-planar segment of its own) the prior must leave alone
    rng = np.random.default_rng(3)
    depth[60:90, 20:60] = rng.uniform(1.5, 2.5, (30, 40)).astype(np.float32)
    planes[60:90, 20:60] = planes.max() + 1
    frame = Frame(np.full(depth.shape + (3,), 128, np.uint8), depth, K, T)
    per_pixel, lab = _label_image(prior, frame, planes)
    feats = prior.features(lab)
    labelled = lab.label >= 0
    assert labelled.any() and (~labelled).any()
    # a hard label's feature is its class embedding; unlabelled rows are zero
    hard = labelled & (lab.weights.max(1).values > 0.999)
    assert torch.allclose(feats[hard].double(), emb[lab.label[hard]], atol=1e-5)
    assert torch.all(feats[~labelled] == 0)
    assert torch.all((lab.confidence[labelled] > 0) & (lab.confidence[labelled] <= 1))


def test_gravity_is_validated():
    assert np.allclose(check_gravity([0, 0, -9.81]), [0, 0, -1])
    assert check_gravity(None) is None
    for bad in ([0, 0, 0], [1, 2], [float("nan"), 0, 1], "down"):
        with pytest.raises(ConfigError, match="gravity"):
            StructurePrior(gravity=bad)


def test_fresh_prior_keeps_the_rules_and_forgets_the_estimates():
    prior = StructurePrior(gravity=(0, 0, -1), floor_tol=0.1)
    T_room = _look(np.array([-1.2, -1.6, 1.45]), (0.2, 0.9, 0.5))
    depth, gt, planes, K = box_room(T_room)
    _, lab = _label_image(prior, Frame(np.full(depth.shape + (3,), 128, np.uint8), depth, K, T_room), planes)
    assert lab.floor_height is not None and prior._floor.counts
    other = prior.fresh()
    assert not other._floor.counts and other.floor_tol == 0.1 and np.allclose(other.gravity, [0, 0, -1])
    assert prior._floor.counts  # the original keeps its own


def _kitchen_run(T: np.ndarray, W: int = 192, H: int = 144, fpx: float = 150.0):
    """Ray-cast floor, back wall (y = 2), a run of base units (front y = 1.4, 0-0.86 m high, x in
    [-1, 1]) and their worktop (z = 0.9, y in [1.4, 2]) of which only a 20 cm strip at the front edge
    returns depth (a dark worktop): depth [H, W] (0 = hole), class and plane id per pixel."""
    K = Intrinsics(fpx, fpx, (W - 1) / 2, (H - 1) / 2)
    u, v = np.meshgrid((np.arange(W) - K.cx) / fpx, (np.arange(H) - K.cy) / fpx)
    d = np.stack([u, v, np.ones_like(u)], -1) @ T[:3, :3].T
    o = T[:3, 3]
    best = np.full((H, W), np.inf)
    cls = np.full((H, W), "", dtype=object)
    plane = np.full((H, W), -1, dtype=np.int64)
    for i, (axis, value, name, inside) in enumerate([
        (2, 0.0, "floor", None),
        (1, 2.0, "wall", None),
        (1, 1.4, "cupboard", lambda p: (np.abs(p[..., 0]) < 1.0) & (p[..., 2] < 0.86)),
        (2, 0.9, "counter", lambda p: (np.abs(p[..., 0]) < 1.0) & (p[..., 1] > 1.4) & (p[..., 1] < 2.0)),
    ]):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (value - o[axis]) / d[..., axis]
        p = o + t[..., None] * d
        ok = (t > 1e-6) & (t < best)
        if inside is not None:
            ok &= inside(p)
        best[ok], cls[ok], plane[ok] = t[ok], name, i
        if name == "counter":
            hole = ok & (p[..., 1] > 1.6)
    depth = np.where(hole, 0.0, best).astype(np.float32)
    plane[hole] = -1
    return depth, cls, plane, K


@pytest.mark.parametrize("worktops", [True, False])
def test_a_narrow_worktop_strip_on_base_units_is_a_counter(worktops):
    prior = StructurePrior(gravity=(0.0, 0.0, -1.0), worktops=worktops)
    rng = np.random.default_rng(0)
    for eye, target in (((0.0, 0.2, 1.6), (0.0, 1.6, 0.6)), ((0.4, 0.3, 1.65), (-0.2, 1.6, 0.7))):
        depth, gt, planes, K = _kitchen_run(_look(np.array(eye), target))
        depth = np.where(depth > 0, depth + rng.normal(0.0, 0.002, depth.shape), 0.0).astype(np.float32)
        rgb = np.full(depth.shape + (3,), 128, np.uint8)
        per_pixel, lab = _label_image(prior, Frame(rgb, depth, K, _look(np.array(eye), target)), planes)
        strip = (gt == "counter") & (planes >= 0)
        assert strip.sum() > 100
        counter = float((per_pixel[strip] == STRUCTURE_CLASSES.index("counter")).mean())
        # the strip (20 cm deep, less where its normals are cut at the hole) is too narrow for a support top: only the worktop rule names it
        assert counter > 0.9 if worktops else counter == 0.0, counter
        fronts = gt == "cupboard"
        assert float((per_pixel[fronts] == STRUCTURE_CLASSES.index("cupboard")).mean()) > 0.9
        assert float((per_pixel[gt == "floor"] == STRUCTURE_CLASSES.index("floor")).mean()) > 0.85


def _kitchen_with_sink(T: np.ndarray, W: int = 256, H: int = 192, fpx: float = 200.0):
    """:func:`_kitchen_run` (plus the worktop's 4 cm front edge) with a sink: an opening in the worktop (x in [-0.3, 0.2], y in [1.62, 1.92])
    over a basin 0.18 m deep (bottom and four walls, all returning depth). Only the front 20 cm of the
    dark worktop returns depth, as there."""
    K = Intrinsics(fpx, fpx, (W - 1) / 2, (H - 1) / 2)
    u, v = np.meshgrid((np.arange(W) - K.cx) / fpx, (np.arange(H) - K.cy) / fpx)
    d = np.stack([u, v, np.ones_like(u)], -1) @ T[:3, :3].T
    o = T[:3, 3]
    best = np.full((H, W), np.inf)
    cls = np.full((H, W), "", dtype=object)
    plane = np.full((H, W), -1, dtype=np.int64)
    x0, x1, y0, y1, bottom, top = -0.3, 0.2, 1.62, 1.92, 0.72, 0.9

    def in_sink(p, pad=0.0):
        return (p[..., 0] > x0 - pad) & (p[..., 0] < x1 + pad) & (p[..., 1] > y0 - pad) & (p[..., 1] < y1 + pad)

    def basin_wall(p):
        return in_sink(p, 1e-6) & (p[..., 2] > bottom) & (p[..., 2] < top)

    surfaces = [
        (2, 0.0, "floor", None),
        (1, 2.0, "wall", None),
        (1, 1.4, "cupboard", lambda p: (np.abs(p[..., 0]) < 1.0) & (p[..., 2] < 0.86)),
        (2, top, "counter", lambda p: (np.abs(p[..., 0]) < 1.0) & (p[..., 1] > 1.4) & (p[..., 1] < 2.0) & ~in_sink(p)),
        (1, 1.4, "counter", lambda p: (np.abs(p[..., 0]) < 1.0) & (p[..., 2] >= 0.86) & (p[..., 2] < top)),  # its edge
        (2, bottom, "sink", lambda p: in_sink(p)),
        (0, x0, "sink", basin_wall), (0, x1, "sink", basin_wall), (1, y0, "sink", basin_wall), (1, y1, "sink", basin_wall),
    ]
    hole = np.zeros((H, W), bool)
    for i, (axis, value, name, inside) in enumerate(surfaces):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (value - o[axis]) / d[..., axis]
        p = o + t[..., None] * d
        ok = (t > 1e-6) & (t < best)
        if inside is not None:
            ok &= inside(p)
        best[ok], cls[ok], plane[ok] = t[ok], name, i
        hole[ok] = (name == "counter") & (p[ok][:, 1] > 1.6)
    depth = np.where(hole, 0.0, best).astype(np.float32)
    plane[hole] = -1
    return depth, cls, plane, K


def test_split_carves_the_worktop_and_the_sink_out_of_merged_segments():
    prior = StructurePrior(gravity=(0.0, 0.0, -1.0))
    rng = np.random.default_rng(1)
    views = [((0.0, 0.2, 1.6), (0.0, 1.6, 0.6)), ((0.4, 0.3, 1.65), (-0.2, 1.6, 0.7)), ((-0.2, 0.5, 1.7), (0.0, 1.7, 0.7))]
    for k, (eye, target) in enumerate(views):
        T = _look(np.array(eye), target)
        depth, gt, planes, K = _kitchen_with_sink(T)
        depth = np.where(depth > 0, depth + rng.normal(0.0, 0.002, depth.shape), 0.0).astype(np.float32)
        # the segmenter's mistakes: the worktop strip and the whole sink merged into the fronts' segment
        merged = np.where(np.isin(gt, ["counter", "sink"]) & (planes >= 0), 2, planes)
        ids = torch.from_numpy(compact_labels(merged))
        frame = Frame(np.full(depth.shape + (3,), 128, np.uint8), depth, K, T)
        new_ids, carved = prior.split(frame, ids)
        lab = prior.label(frame, new_ids, carved)
        a = new_ids.numpy()
        per_pixel = np.where(a >= 0, lab.label.numpy()[np.maximum(a, 0)], -1)
        if k == 0:  # no base unit seen before the first frame: nothing to carve by
            assert carved == {} and new_ids is ids
            continue
        names = np.array(STRUCTURE_CLASSES, dtype=object)[np.maximum(per_pixel, 0)]
        names[per_pixel < 0] = ""
        seen_sink = (gt == "sink") & (depth > 0)
        assert seen_sink.sum() > 50
        assert float((names[seen_sink] == "sink").mean()) > 0.6, k  # the basin walls near the rim are worktop-high
        strip = (gt == "counter") & (depth > 0)
        assert float((names[strip] == "counter").mean()) > 0.8, k
        # nothing else is called a sink, and the fronts stay cupboard
        assert float((names[(gt != "sink") & (depth > 0)] == "sink").mean()) < 0.002
        fronts = gt == "cupboard"
        assert float((names[fronts] == "cupboard").mean()) > 0.9
        assert set(carved.values()) == {(STRUCTURE_CLASSES.index("counter"), 0.7), (STRUCTURE_CLASSES.index("sink"), 0.7)}


def test_split_is_off_without_fronts_or_when_disabled():
    T = _look(np.array([0.0, 0.2, 1.6]), (0.0, 1.6, 0.6))
    depth, gt, planes, K = _kitchen_with_sink(T)
    frame = Frame(np.full(depth.shape + (3,), 128, np.uint8), depth, K, T)
    ids = torch.from_numpy(compact_labels(planes))
    for prior in (StructurePrior(gravity=(0, 0, -1), split_worktops=False), StructurePrior(gravity=(0, 0, -1))):
        prior.label(frame, ids)  # sees the fronts
        out, carved = prior.split(frame, ids)
        assert (carved == {}) == (not prior.split_worktops)
        assert prior.fresh()._fronts == []


def _raycast(T: np.ndarray, surfaces, W: int = 192, H: int = 144, fpx: float = 150.0):
    """Depth [H, W], class and surface id per pixel of (axis, value, name, inside) planes."""
    K = Intrinsics(fpx, fpx, (W - 1) / 2, (H - 1) / 2)
    u, v = np.meshgrid((np.arange(W) - K.cx) / fpx, (np.arange(H) - K.cy) / fpx)
    d = np.stack([u, v, np.ones_like(u)], -1) @ T[:3, :3].T
    o = T[:3, 3]
    best = np.full((H, W), np.inf)
    cls = np.full((H, W), "", dtype=object)
    plane = np.full((H, W), -1, dtype=np.int64)
    for i, (axis, value, name, inside) in enumerate(surfaces):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (value - o[axis]) / d[..., axis]
        p = o + t[..., None] * d
        ok = (t > 1e-6) & (t < best)
        if inside is not None:
            ok &= inside(p)
        best[ok], cls[ok], plane[ok] = t[ok], name, i
    return best.astype(np.float32), cls, plane, K


@pytest.mark.parametrize("chairs", [True, False])
def test_a_chair_back_and_seat_are_a_chair_and_a_low_wide_panel_is_not(chairs):
    def box(x0, x1, y0, y1, z0, z1):
        return lambda p: ((p[..., 0] > x0) & (p[..., 0] < x1) & (p[..., 1] > y0) & (p[..., 1] < y1)
                          & (p[..., 2] > z0) & (p[..., 2] < z1))

    surfaces = [
        (2, 0.0, "floor", None), (1, 2.5, "wall", None),
        (1, 0.9, "chair", box(-0.22, 0.22, 0.0, 3.0, 0.47, 0.92)),  # the back, 0.47-0.92 m, 0.44 m wide
        (2, 0.45, "chair", box(-0.22, 0.22, 0.48, 0.9, 0.0, 3.0)),  # the seat, 0.44 x 0.42 m at 0.45 m
        (1, 1.8, "cupboard", box(0.6, 1.8, 0.0, 3.0, 0.0, 0.88)),  # a base-unit front, 1.2 m wide
    ]
    prior = StructurePrior(gravity=(0.0, 0.0, -1.0), chairs=chairs)
    for eye in ((0.1, -0.6, 1.5), (-0.3, -0.4, 1.4)):
        T = _look(np.array(eye), (0.3, 1.2, 0.4))
        depth, gt, planes, K = _raycast(T, surfaces)
        per_pixel, _ = _label_image(prior, Frame(np.full(depth.shape + (3,), 128, np.uint8), depth, K, T), planes)
        chair = gt == "chair"
        assert chair.sum() > 200
        acc = float((per_pixel[chair] == STRUCTURE_CLASSES.index("chair")).mean())
        assert acc > 0.9 if chairs else acc == 0.0, acc
        assert float((per_pixel[gt == "cupboard"] == STRUCTURE_CLASSES.index("cupboard")).mean()) > 0.9
        assert float((per_pixel[~chair] == STRUCTURE_CLASSES.index("chair")).mean()) == 0.0


@pytest.mark.parametrize("upper_planar", [True, False])
def test_a_wall_split_by_a_wall_shelf_is_not_a_base_unit(upper_planar):
    # a wall (y = 2) cut in two segments by a shelf at 0.9 m: its lower part (floor to 0.88 m, 2 m wide)
    # looks like a base-unit front on its own; the wall above it (planar or, with posters and screens,
    # not planar enough to be called wall) is in the same plane, so it is a wall and not remembered
    surfaces = [
        (2, 0.0, "floor", None),
        (1, 2.0, "wall", lambda p: p[..., 2] < 0.88),
        (2, 0.9, "shelf", lambda p: (p[..., 1] > 1.8) & (p[..., 1] < 2.0)),
        (1, 2.0, "wall", lambda p: p[..., 2] >= 0.88),
    ]
    prior = StructurePrior(gravity=(0.0, 0.0, -1.0))
    rng = np.random.default_rng(2)
    T = _look(np.array([0.0, -0.8, 1.5]), (0.0, 2.0, 0.7))
    depth, gt, planes, K = _raycast(T, surfaces)
    if not upper_planar:  # clutter on the upper wall: its own segment is no plane, its points mostly still are
        upper = planes == 3
        depth = np.where(upper & (rng.random(depth.shape) < 0.3), depth - rng.uniform(0.1, 0.4, depth.shape), depth)
        depth = depth.astype(np.float32)
    per_pixel, lab = _label_image(prior, Frame(np.full(depth.shape + (3,), 128, np.uint8), depth, K, T), planes)
    lower = planes == 1
    assert lower.sum() > 500
    assert float((per_pixel[lower] == STRUCTURE_CLASSES.index("wall")).mean()) > 0.9
    assert prior._fronts == [] and prior._base_tops == []


def _plane_fit_reference(prior, p, zc):
    """The per-segment loop the batched fit replaced (one segment's points p [n, 3], ranges zc [n])."""
    z_med = float(np.median(zc))
    tol = max(prior.planar_tol, 2.0 * (0.0012 + 0.0019 * z_med**2))
    inl = np.ones(len(p), bool)
    for _ in range(2):
        mu = p[inl].mean(0)
        ev, evec = np.linalg.eigh(np.cov((p[inl] - mu).T))
        inl_new = np.abs((p - mu) @ evec[:, 0]) < tol
        if inl_new.sum() < max(prior.min_pixels, 0.5 * len(p)):
            break
        inl = inl_new
    return mu, ev, evec[:, 0], float(inl.mean())


def test_batched_plane_fits_match_the_per_segment_fit():
    """Planes with outliers (some refits kept, some not), a curved patch, a tiny and an empty segment."""
    rng = np.random.default_rng(7)
    prior = StructurePrior(torch.zeros(len(STRUCTURE_CLASSES), 4))
    segs = []
    for m in range(9):
        n = [400, 60, 900, 35, 0, 250, 1200, 80, 500][m]
        uv = rng.uniform(-0.5, 0.5, (n, 2))
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        e1 = np.cross(normal, [0.3, 0.5, 0.8])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        off = rng.normal(0, [0.002, 0.004, 0.05][m % 3], n)  # thin / noisy / thick (a refit may be refused)
        if m == 5:
            off = 0.6 * (uv**2).sum(1)  # curved
        p = uv[:, :1] * e1 + uv[:, 1:] * e2 + off[:, None] * normal + rng.normal(0, 1, 3) + [0, 0, 2.5]
        out = rng.random(n) < 0.2  # mugs on a table
        p[out] += normal * rng.uniform(0.03, 0.2, out.sum())[:, None]
        segs.append(p)
    pts = np.concatenate(segs)
    seg = np.repeat(np.arange(len(segs)), [len(p) for p in segs])
    starts = np.searchsorted(seg, np.arange(len(segs) + 1))
    zc = np.linalg.norm(pts, axis=1)
    mu, ev, evec, planar = prior._plane_fits(pts, seg, starts, zc, len(segs))
    checked = 0
    for m, p in enumerate(segs):
        if len(p) < prior.min_pixels:
            continue
        mu_r, ev_r, n_r, planar_r = _plane_fit_reference(prior, p, zc[starts[m]:starts[m + 1]])
        assert planar[m] == pytest.approx(planar_r, abs=1e-12), m
        assert np.allclose(mu[m], mu_r, atol=1e-9) and np.allclose(ev[m], ev_r, rtol=1e-6, atol=1e-12), m
        assert abs(abs(evec[m][:, 0] @ n_r) - 1) < 1e-9, m
        checked += 1
    assert checked == 8 and len({round(v, 3) for v in planar[[0, 2, 5, 6]]}) > 2  # not all the same


def _worktop_scene(T: np.ndarray, extra=(), W: int = 192, H: int = 144, fpx: float = 150.0):
    """Floor, back wall (y = 2), base units (front y = 1.4, 0-0.86 m, x in [-1, 1]) under a dark worktop
    (z = 0.9, y 1.4-2, its 4 cm edge on the front plane) that returns depth only on its front 20 cm,
    plus ``extra`` surfaces; ``holes(p)`` punch holes: depth [H, W] (0 = hole), the ray-cast depth
    without holes, class and plane id per pixel, K."""
    box = lambda x0, x1, y0, y1, z0, z1: lambda p: (  # noqa: E731
        (p[..., 0] > x0) & (p[..., 0] < x1) & (p[..., 1] > y0) & (p[..., 1] < y1) & (p[..., 2] > z0) & (p[..., 2] < z1))
    surfaces = [
        (2, 0.0, "floor", None), (1, 2.0, "wall", None),
        (1, 1.4, "cupboard", box(-1, 1, -9, 9, -1, 0.86)),
        (1, 1.4, "counter", box(-1, 1, -9, 9, 0.86, 0.9)),
        (2, 0.9, "counter", box(-1, 1, 1.4, 2.0, -9, 9)),
        *extra,
    ]
    with np.errstate(invalid="ignore"):  # rays parallel to a plane (inf * 0)
        depth, cls, plane, K = _raycast(T, surfaces, W, H, fpx)
        truth = depth.copy()
    u, v = np.meshgrid((np.arange(W) - K.cx) / fpx, (np.arange(H) - K.cy) / fpx)
    with np.errstate(invalid="ignore"):
        p = T[:3, 3] + depth[..., None] * (np.stack([u, v, np.ones_like(u)], -1) @ T[:3, :3].T)
    dark = (cls == "counter") & (p[..., 2] > 0.89) & (p[..., 1] > 1.6)
    return np.where(dark, 0.0, depth).astype(np.float32), truth, cls, plane, K, p


_EYE_LEARN, _EYE_FILL = ((0.0, 0.2, 1.6), (0.0, 1.6, 0.6)), ((0.3, 0.3, 1.65), (-0.1, 1.6, 0.7))


def _prior_that_knows_the_units(**options) -> StructurePrior:
    prior = StructurePrior(gravity=(0.0, 0.0, -1.0), fill_holes=True, **options)
    T = _look(np.array(_EYE_LEARN[0]), _EYE_LEARN[1])
    depth, _, _, planes, K, _ = _worktop_scene(T)
    _label_image(prior, Frame(np.full(depth.shape + (3,), 128, np.uint8), depth, K, T), planes)
    assert prior._fronts, "the first view must teach the prior its base units"
    return prior


def test_fill_puts_a_dark_worktop_on_its_plane_with_a_lower_confidence():
    prior = _prior_that_knows_the_units(fill_max_area=0.5)
    T = _look(np.array(_EYE_FILL[0]), _EYE_FILL[1])
    depth, truth, cls, planes, K, p = _worktop_scene(T)
    frame = Frame(np.full(depth.shape + (3,), 128, np.uint8), depth, K, T)
    assert StructurePrior(gravity=(0.0, 0.0, -1.0)).fill_depth_holes(frame) is None  # off by default
    out = prior.fill_depth_holes(frame)
    assert out is not None
    filled_depth, conf, comps = (x.numpy() for x in out[:3])
    assert set(out[3]) == {"worktop"}
    hole = depth == 0
    filled = comps >= 0
    assert hole.sum() > 500 and not (filled & ~hole).any()
    # the dark worktop over the units' extent seen in the first view (5th-95th percentile: |x| < 0.86)
    assert filled[hole & (np.abs(p[..., 0]) < 0.8)].mean() > 0.99
    assert not filled[hole & (np.abs(p[..., 0]) > 0.92)].any()  # (the footprint test at the edge and 10 cm above it)
    # the depth of the ray's intersection with the worktop's surface (z = 0.9), not the fronts' top (0.86)
    np.testing.assert_allclose(filled_depth[filled], truth[filled], rtol=1e-4, atol=1e-4)
    assert np.array_equal(filled_depth[~hole], depth[~hole])  # sensed pixels untouched
    assert np.all(conf[filled] == prior.fill_confidence) and np.all(conf[~filled] == 1.0)
    assert prior.fill_confidence < 1.0


def test_fill_leaves_holes_off_the_worktop_or_inside_an_occluder_empty():
    # a hole in the wall above the worktop (its rays never meet the worktop over the units), and a
    # dark patch on a board held in front of the units whose rays would reach the worktop behind it
    board = (1, 1.2, "board", lambda p: (np.abs(p[..., 0] + 0.1) < 0.3) & (p[..., 2] > 0.95) & (p[..., 2] < 1.4))
    T = _look(np.array(_EYE_FILL[0]), _EYE_FILL[1])
    depth, truth, cls, planes, K, p = _worktop_scene(T, extra=[board])
    wall_hole = (cls == "wall") & (np.abs(p[..., 0]) < 0.3) & (np.abs(p[..., 2] - 1.3) < 0.08)
    board_hole = (cls == "board") & (np.abs(p[..., 0] + 0.1) < 0.15) & (np.abs(p[..., 2] - 1.15) < 0.08)
    assert wall_hole.sum() > 30 and board_hole.sum() > 30
    depth[wall_hole | board_hole] = 0.0
    frame = Frame(np.full(depth.shape + (3,), 128, np.uint8), depth, K, T)
    comps = _prior_that_knows_the_units(fill_max_area=0.5).fill_depth_holes(frame)[2].numpy()
    dark = (depth == 0) & ~wall_hole & ~board_hole
    # the worktop itself is still filled (bar a piece mostly bordered by the board)
    assert (comps[dark & (np.abs(p[..., 0]) < 0.8)] >= 0).mean() > 0.95
    assert not (comps[wall_hole] >= 0).any()
    assert not (comps[board_hole] >= 0).any()
    # the board's hole does lie on rays to the worktop: only its occluding border keeps it empty
    loose = _prior_that_knows_the_units(fill_max_area=0.5, fill_max_occluded=1.0, fill_min_support=0.0)
    assert (loose.fill_depth_holes(frame)[2].numpy()[board_hole] >= 0).mean() > 0.9
    assert not (loose.fill_depth_holes(frame)[2].numpy()[wall_hole] >= 0).any()


def test_fill_caps_the_hole_size_and_the_number_of_holes():
    T = _look(np.array(_EYE_FILL[0]), _EYE_FILL[1])
    depth, truth, cls, planes, K, p = _worktop_scene(T)
    # the dark worktop in two pieces: a sensed bar across it (x in [-0.05, 0.05]) splits the hole
    bar = (cls == "counter") & (np.abs(p[..., 0]) < 0.05)
    depth[bar] = truth[bar]
    frame = Frame(np.full(depth.shape + (3,), 128, np.uint8), depth, K, T)
    hole = depth == 0
    biggest = 0.7 * hole.sum() / hole.size  # (the larger piece is well under 70% of the hole)
    comps = _prior_that_knows_the_units(fill_max_area=0.5).fill_depth_holes(frame)[2].numpy()
    assert comps.max() == 1  # two holes
    areas = np.bincount(comps[comps >= 0])
    assert _prior_that_knows_the_units(fill_max_area=areas.min() / hole.size / 2).fill_depth_holes(frame) is None
    one = _prior_that_knows_the_units(fill_max_area=0.5, fill_max_segments=1).fill_depth_holes(frame)[2].numpy()
    assert one.max() == 0 and (one >= 0).sum() == areas.max() < biggest * hole.size
    with pytest.raises(ConfigError, match="fill_max_area"):
        StructurePrior(fill_max_area=1.5)
    with pytest.raises(ConfigError, match="fill_confidence"):
        StructurePrior(fill_confidence=0.0)


@pytest.mark.parametrize("fill_walls", [True, False])
def test_fill_walls_puts_a_screen_in_its_wall_and_leaves_a_hole_in_an_object_in_front_empty(fill_walls):
    # a screen on the back wall (y = 2, 1.2-1.5 m high) returns no depth; so does a patch of a box
    # standing 0.8 m in front of the wall (an occluder, not something mounted on the wall)
    box = (1, 1.2, "box", lambda p: (p[..., 0] > 0.45) & (p[..., 0] < 0.85) & (p[..., 2] > 0.9) & (p[..., 2] < 1.7))
    prior = StructurePrior(gravity=(0.0, 0.0, -1.0), fill_holes=True, fill_walls=fill_walls, fill_max_area=0.5)
    eye, target = np.array([0.0, 0.0, 1.6]), (0.0, 2.0, 1.1)
    T = _look(eye, target)
    depth, truth, cls, planes, K, p = _worktop_scene(T, extra=[box], H=192)
    frame = Frame(np.full(depth.shape + (3,), 128, np.uint8), depth, K, T)
    _label_image(prior, frame, planes)  # learns the wall (and the base units)
    assert bool(prior._walls) == fill_walls
    screen = (cls == "wall") & (np.abs(p[..., 0] + 0.2) < 0.3) & (p[..., 2] > 1.2) & (p[..., 2] < 1.5)
    patch = (cls == "box") & (np.abs(p[..., 0] - 0.65) < 0.1) & (np.abs(p[..., 2] - 1.3) < 0.15)
    assert screen.sum() > 200 and patch.sum() > 30
    holed = depth.copy()
    holed[screen | patch] = 0.0
    out = prior.fill_depth_holes(Frame(np.full(depth.shape + (3,), 128, np.uint8), holed, K, T))
    if not fill_walls:
        assert out is None or (not (out[2].numpy()[screen] >= 0).any() and set(out[3]) <= {"worktop"})
        return
    comps = out[2].numpy()
    kinds = np.array(out[3], dtype=object)
    assert (comps[screen] >= 0).all() and set(kinds[comps[screen]]) == {"wall"}
    np.testing.assert_allclose(out[0].numpy()[screen], truth[screen], rtol=1e-4, atol=1e-4)
    assert not (comps[patch] >= 0).any()
