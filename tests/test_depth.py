"""Depth sources (issue 17): stereo depth from colour only, completion, supplied confidence, frames without depth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from embodiedsplat import Frame, FrameError, MapConfig, OnlineMapper
from embodiedsplat.depth import CompletedDepth, PlaneSweepStereo, available_depth_sources, sensor_holes
from embodiedsplat.errors import ConfigError
from embodiedsplat.gaussians import local_gaussians

from depth_scenes import K, TwoPlanes, pose_at


@pytest.fixture(scope="module")
def scene():
    return TwoPlanes(seed=3)


def frame(scene, T, with_depth=False):
    rgb, depth = scene.render(T)
    return Frame(rgb, depth if with_depth else None, K, T), depth


def test_stereo_depth_of_a_known_scene_is_within_a_few_percent(scene):
    stereo = PlaneSweepStereo(width=160, planes=64, references=2, confidence_min=0.3)
    for x in (0.0, 0.1):                       # two references to the left
        stereo.observe(frame(scene, pose_at(x, 2.0))[0])
    cur, truth = frame(scene, pose_at(0.2, 1.0))
    est = stereo.estimate(cur, (0.5, 6.0))
    assert not est.reference_only and est.stats["references"] == 2
    m = est.depth > 0
    assert float(m.float().mean()) > 0.6      # most pixels get depth
    rel = ((est.depth[m] - torch.from_numpy(truth)[m]).abs() / torch.from_numpy(truth)[m]).double()
    assert float(rel.mean()) < 0.05 and float(rel.median()) < 0.02
    assert float((rel < 0.25).double().mean()) > 0.97
    assert bool(((est.confidence[m] >= 0.3) & (est.confidence[m] <= 1)).all())


def test_pure_rotation_gives_low_confidence_and_no_gaussians(scene):
    # forced to match against a reference from the same centre: no parallax, so no confidence
    stereo = PlaneSweepStereo(width=160, planes=64, references=1, confidence_min=0.0, min_baseline_ratio=0.0)
    stereo.observe(frame(scene, pose_at(0.0, 0.0))[0])
    est = stereo.estimate(frame(scene, pose_at(0.0, 8.0))[0], (0.5, 6.0))
    assert float(est.confidence.mean()) < 0.02 and float((est.confidence >= 0.3).float().mean()) < 0.01
    # through the mapper: every frame of an in-place rotation adds nothing
    mapper = OnlineMapper(MapConfig(depth_source="mvs", keyframe_distance=0.05))
    reports = [mapper.add_frame(frame(scene, pose_at(0.0, yaw))[0]) for yaw in (0, 6, 12, 18, 24)]
    assert sum(r.keyframe for r in reports) >= 4
    assert len(mapper) == 0 and all(r.num_appended == 0 for r in reports)


def test_first_frame_is_reference_only_then_colour_only_frames_map(scene):
    mapper = OnlineMapper(MapConfig())          # "auto": frames without depth use mvs
    first = mapper.add_frame(frame(scene, pose_at(0.0))[0])
    assert first.keyframe and first.reference_only and first.num_appended == 0 and len(mapper) == 0
    assert first.note.startswith("reference only") and first.depth_source == "mvs"
    assert first.to_dict()["reference_only"] is True
    r = mapper.add_frame(frame(scene, pose_at(0.12))[0])
    assert r.keyframe and not r.reference_only and r.num_appended > 1000 and r.depth_source == "mvs"
    # the Gaussians sit on the true surfaces, wall z = 3 or floor y = 1 (one reference, the default range:
    # 64 planes over 0.3-8 m are 0.46 m apart at 3 m, refined to a fraction of that)
    g = mapper.gaussians().means.double()
    off = torch.minimum((g[:, 2] - 3.0).abs(), (g[:, 1] - 1.0).abs())
    assert float(off.median()) < 0.1 and float((off < 0.25).double().mean()) > 0.9
    # a later frame sweeps the range the map has (not the default)
    near, far = mapper._depth_range(frame(scene, pose_at(0.24))[0])
    assert 0.5 < near < 2.5 and 3.0 < far < 9.0
    # the stereo references are part of the state: a restored map goes on without a new reference frame
    restored = OnlineMapper.from_state_dict(mapper.state_dict())
    assert not restored.add_frame(frame(scene, pose_at(0.36))[0]).reference_only


def test_sensor_frames_keep_their_behaviour_and_missing_depth_is_refused(scene):
    T = pose_at(0.0)
    f, _ = frame(scene, T, with_depth=True)
    a, b = OnlineMapper(MapConfig()), OnlineMapper(MapConfig(depth_source="sensor"))
    ra, rb = a.add_frame(f), b.add_frame(f)
    assert ra.depth_source == rb.depth_source == "sensor" and not ra.reference_only
    assert torch.equal(a.gaussians().means, b.gaussians().means) and ra.num_appended > 1000
    with pytest.raises(FrameError) as e:
        b.add_frame(frame(scene, pose_at(0.2))[0])
    assert e.value.field == "depth" and "sensor" in str(e.value)
    assert b.frames_received == 1
    with pytest.raises(ConfigError):
        MapConfig(depth_source="mvs", mvs_width=3)
    with pytest.raises(ConfigError):
        OnlineMapper(MapConfig(depth_source="lidar"))
    assert {"sensor", "mvs", "completion", "supplied"} <= set(available_depth_sources())


def test_supplied_confidence_scales_omega_and_zero_is_a_hole(scene):
    f, depth = frame(scene, pose_at(0.0), with_depth=True)
    cfg = MapConfig(min_confidence=0.01)
    conf = torch.full(depth.shape, 0.5)
    conf[:, :40] = 0.0
    full = local_gaussians(f, cfg, backend="torch")
    base = local_gaussians(f.with_depth(f.depth.masked_fill(conf == 0, 0.0)), cfg, backend="torch")  # same holes
    assert len(base) < len(full)
    for backend in ("torch", "numba"):
        half = local_gaussians(f, cfg, backend=backend, depth_confidence=conf)
        assert torch.equal(half.cell, base.cell)                              # the left strip is gone
        assert torch.allclose(half.confidence, (base.confidence * 0.5).clamp_min(0.01), atol=1e-6)
    m = OnlineMapper(MapConfig(depth_source="supplied", min_confidence=0.01))
    m.add_frame(Frame(f.rgb, f.depth, K, f.pose, depth_confidence=conf))
    assert len(m) == len(half)
    with pytest.raises(FrameError) as e:
        Frame(f.rgb, None, K, f.pose, depth_confidence=conf)
    assert e.value.field == "depth_confidence"
    with pytest.raises(FrameError):
        Frame(f.rgb, f.depth, K, f.pose, depth_confidence=conf + 1.0)


def test_completion_fills_holes_only(scene):
    stereo = PlaneSweepStereo(width=160, planes=64, references=2)
    for x in (0.0, 0.1):
        stereo.observe(frame(scene, pose_at(x, 2.0))[0])
    rgb, truth = scene.render(pose_at(0.2, 1.0))
    rng = np.random.default_rng(0)
    sensor = truth.copy() * (1 + 0.003 * rng.standard_normal(truth.shape)).astype(np.float32)
    sensor[30:70, 40:90] = 0.0                 # a dropout region
    sensor[rng.random(truth.shape) < 0.05] = 0.0
    comp = CompletedDepth(stereo)
    f = Frame(rgb, sensor, K, pose_at(0.2, 1.0))
    holes = sensor_holes(f.depth, 1e-3, 10.0)
    est = comp.estimate(f)
    kept = ~holes
    assert torch.equal(est.depth[kept], f.depth[kept])                      # sensor pixels untouched
    assert torch.equal(est.confidence[kept], torch.ones(int(kept.sum())))
    filled = holes & (est.depth > 0)
    assert est.stats["filled"] == int(filled.sum()) > 0.6 * int(holes.sum())
    t = torch.from_numpy(truth)
    rel = (est.depth[filled] - t[filled]).abs() / t[filled]
    assert float(rel.mean()) < 0.05
    assert bool((est.confidence[filled] > 0).all() and (est.confidence[filled] <= 1).all())


def test_box_filter_is_the_mean_of_the_window_inside_the_image():
    import torch.nn.functional as F

    from embodiedsplat.depth.mvs import _box

    x = torch.rand(2, 13, 17, generator=torch.Generator().manual_seed(0))
    for k in (1, 3, 5, 7, 9):
        want = F.avg_pool2d(x[:, None], k, 1, k // 2, count_include_pad=False)[:, 0]
        assert torch.allclose(_box(x, k), want, atol=1e-5), k


def test_default_stereo_recovers_a_known_scene_and_sweeps_a_wide_range_finer():
    from embodiedsplat.depth.registry import stereo_from_config

    scene = TwoPlanes(seed=5)
    stereo = stereo_from_config(MapConfig())
    assert stereo.plane_count(1.0, 5.0) == stereo.planes                     # a map's range: the base count
    assert stereo.planes < stereo.plane_count(0.3, 8.0) <= 3 * stereo.planes  # the default range: finer
    for x in (0.0, 0.08, 0.16):
        stereo.observe(frame(scene, pose_at(x, 2.0))[0])
    cur, truth = frame(scene, pose_at(0.26, 1.0))
    est = stereo.estimate(cur, (1.0, 6.0))
    m = est.depth > 0
    t = torch.from_numpy(truth)
    rel = ((est.depth[m] - t[m]).abs() / t[m]).double()
    assert float(m.float().mean()) > 0.7 and est.stats["references"] == 3
    assert float(rel.mean()) < 0.05 and float((rel < 0.25).double().mean()) > 0.97


def test_geometric_check_against_the_references_depth(scene):
    """A reference keyframe that got the true depth raises the confidence of an estimate that agrees with
    it; one that got a wrong depth (x 1.3) lowers it; the references' depths survive a state round trip."""
    from embodiedsplat.depth import DepthEstimate

    cur, truth = frame(scene, pose_at(0.2, 1.0))
    conf = {}
    for name, factor in (("none", None), ("true", 1.0), ("wrong", 1.3)):
        stereo = PlaneSweepStereo(width=160, planes=24, references=2, confidence_min=0.1, geo_tolerance=0.1)
        for x in (0.0, 0.1):
            f, d = frame(scene, pose_at(x, 2.0))
            stereo.observe(f, None if factor is None else DepthEstimate(torch.from_numpy(d) * factor))
        est = stereo.estimate(cur, (0.5, 6.0))
        conf[name] = est.confidence
        if name == "wrong":
            restored = PlaneSweepStereo(width=160, planes=24, references=2, confidence_min=0.1, geo_tolerance=0.1)
            restored.load_state_dict(stereo.state_dict())
            assert all(torch.equal(a.depth, b.depth) for a, b in zip(stereo.views, restored.views))
            assert torch.equal(restored.estimate(cur, (0.5, 6.0)).confidence, est.confidence)
    none, true, wrong = conf["none"], conf["true"], conf["wrong"]
    low = (none > 0) & (none < 0.6)                    # not clamped at 1 when raised x 1.5
    assert float(low.float().mean()) > 0.1
    assert float(((true[low] - 1.5 * none[low]).abs() < 1e-4).float().mean()) > 0.9
    seen = none >= 1 / 0.3 * 0.1                       # still above the threshold when lowered x 0.3
    assert float(((wrong[seen] - 0.3 * none[seen]).abs() < 1e-4).float().mean()) > 0.9
    assert int((wrong > 0).sum()) < int((none > 0).sum())  # some drop under the threshold


# ------------------------------------------------ numba kernels of the plane sweep vs the torch reference
def test_numba_box_filter_matches_the_shifted_add_box_in_float64():
    from embodiedsplat.depth._mvs_numba import box_numba
    from embodiedsplat.depth.mvs import _box

    gen = torch.Generator().manual_seed(1)
    for shape in ((3, 13, 17), (1, 120, 160), (2, 5, 4)):  # windows wider than the image included
        x = torch.rand(*shape, generator=gen) * 2 - 0.5
        for k in (1, 3, 7, 9):
            want = _box(x.double(), k)
            got = box_numba(x, k)
            assert got.dtype == torch.float32 and got.shape == x.shape
            assert float((got.double() - want).abs().max()) < 1e-6, (shape, k)
    x = torch.rand(1, 1, 9, 11, generator=gen)            # leading dims kept
    assert torch.allclose(box_numba(x, 5).double(), _box(x.double(), 5), atol=1e-6)


def _pair(scene, planes=32):
    from embodiedsplat.depth.mvs import StereoView, _box, _rays, _relative, working_gray

    cur, _ = frame(scene, pose_at(0.2, 1.0))
    refv, _ = frame(scene, pose_at(0.0, 3.0))
    g, Kw = working_gray(cur.rgb, cur.intrinsics, 160, "cpu")
    rg, Kr = working_gray(refv.rgb, refv.intrinsics, 160, "cpu")
    ref = StereoView(rg, refv.pose.double(), Kr)
    h, w = g.shape
    A, B = _relative(ref.pose, cur.pose, Kr, "cpu")
    a, b = A @ _rays(Kw, h, w, "cpu"), B[:, None]
    inv = torch.linspace(1 / 0.5, 1 / 6.0, planes)
    mu = _box(g[None, None], 7)[0, 0]
    var = (_box((g * g)[None, None], 7)[0, 0] - mu * mu).clamp_min(0)
    return g, mu, var, ref, a, b, inv


def test_numba_cost_volume_matches_the_torch_reference(scene):
    from embodiedsplat.depth._mvs_numba import zncc_cost_numba
    from embodiedsplat.depth.mvs import StereoView, _zncc_cost

    g, mu, var, ref, a, b, inv = _pair(scene)
    S, (h, w) = inv.shape[0], g.shape
    cost_sum, count = torch.full((S, h, w), 0.25), torch.ones(S, h, w)
    cost, ok = zncc_cost_numba(g, mu, var, ref.gray, a, b, 1.0 / inv, 7, cost_sum, count)
    ref64 = StereoView(ref.gray.double(), ref.pose, ref.K)
    want, want_ok = _zncc_cost(g.double(), mu.double(), var.double(), ref64, a.double(), b.double(),
                               inv.double()[:, None].expand(S, h * w), 7)
    assert 0.3 < float(ok.float().mean()) < 1.0               # some of the planes leave the reference
    assert float((ok != want_ok).float().mean()) < 1e-4       # window-at-the-edge ties only
    same = ok == want_ok
    d = (cost.double() - want)[same].abs()
    assert float(d.max()) < 0.02 and float(d.mean()) < 1e-5   # float32 rounding (flat windows amplify it)
    assert bool((cost[~ok] == 1).all())
    # the kernel adds the seen costs to the running sums
    assert torch.allclose(cost_sum, 0.25 + torch.where(ok, cost, 0.0)) and torch.equal(count, 1.0 + ok.float())


def test_numba_winner_agreement_and_joint_match_the_torch_reference():
    from embodiedsplat.depth._mvs_numba import agreement_numba, joint_numba, winner_numba
    from embodiedsplat.depth.mvs import _agreement, _winner

    gen = torch.Generator().manual_seed(2)
    for S in (3, 24):
        joint = torch.rand(S, 11, 13, generator=gen)   # continuous: no ties
        for got, want in zip(winner_numba(joint), _winner(joint)):
            assert torch.equal(got, want)
        cost = torch.rand(S, 11, 13, generator=gen)
        ok = torch.rand(S, 11, 13, generator=gen) > 0.3
        idx = torch.randint(0, S, (11, 13), generator=gen)
        for got, want in zip(agreement_numba(cost, ok, idx), _agreement(cost, ok, idx)):
            assert torch.equal(got, want)
        count = torch.randint(0, 3, (S, 11, 13), generator=gen).float()
        sums = torch.rand(S, 11, 13, generator=gen) * count
        assert torch.allclose(joint_numba(sums, count), torch.where(count > 0, sums / count.clamp_min(1), 1.0))


def test_stereo_backends_agree_and_bad_backends_are_refused(scene):
    est = {}
    for backend in ("torch", "numba"):
        stereo = PlaneSweepStereo(width=160, planes=24, references=2, backend=backend)
        for x in (0.0, 0.1):
            stereo.observe(frame(scene, pose_at(x, 2.0))[0])
        est[backend] = stereo.estimate(frame(scene, pose_at(0.2, 1.0))[0], (0.5, 6.0))
    t, n = est["torch"], est["numba"]
    both = (t.depth > 0) & (n.depth > 0)
    assert float(both.float().mean()) > 0.6
    assert float(((t.depth > 0) != (n.depth > 0)).float().mean()) < 0.01   # threshold near-ties only
    rel = ((t.depth - n.depth).abs() / t.depth.clamp_min(1e-6))[both]
    assert float((rel < 1e-3).float().mean()) > 0.99
    assert PlaneSweepStereo().backend == "numba"        # "auto" on the CPU
    with pytest.raises(ConfigError):
        PlaneSweepStereo(backend="cuda-please")
    with pytest.raises(ConfigError):
        PlaneSweepStereo(device="meta", backend="numba")


def test_numba_working_gray_is_the_area_resized_luma():
    from embodiedsplat import Intrinsics
    from embodiedsplat.depth.mvs import working_gray

    gen = torch.Generator().manual_seed(4)
    K0 = Intrinsics(525.0, 525.0, 320.0, 240.0)
    for H, W, width in ((480, 640, 160), (37, 53, 16), (480, 640, 150), (20, 30, 64)):  # integer, uneven, none
        rgb = torch.randint(0, 256, (H, W, 3), dtype=torch.uint8, generator=gen)
        want, Kw = working_gray(rgb, K0, width, "cpu")
        got, Kg = working_gray(rgb, K0, width, "cpu", "numba")
        assert got.shape == want.shape and Kg == Kw
        assert float((got - want).abs().max()) < 1e-6, (H, W, width)


def test_numba_upsampling_matches_the_torch_reference():
    from embodiedsplat.depth.mvs import upsample_depth

    gen = torch.Generator().manual_seed(5)
    for (h, w), (H, W) in (((120, 160), (480, 640)), ((7, 9), (30, 41)), ((12, 16), (12, 33))):
        depth = 0.5 + 4 * torch.rand(h, w, generator=gen)
        depth[torch.rand(h, w, generator=gen) < 0.3] = 0      # holes: no depth next to them
        conf = torch.rand(h, w, generator=gen) * (depth > 0)
        want_d, want_c = upsample_depth(depth, conf, H, W)
        got_d, got_c = upsample_depth(depth, conf, H, W, "numba")
        assert torch.equal(got_d > 0, want_d > 0), (h, w, H, W)
        assert 0.1 < float((got_d > 0).float().mean()) < 0.9
        assert torch.allclose(got_d, want_d, rtol=1e-5, atol=1e-6) and torch.allclose(got_c, want_c, atol=1e-6)


def test_warm_up_compiles_every_stereo_kernel():
    from numba.core.dispatcher import Dispatcher

    import embodiedsplat.depth._mvs_numba as kernels
    from embodiedsplat.depth.mvs import warm_up_kernels

    warm_up_kernels()
    helpers = {"_box_plane", "_warp_plane", "_taps"}  # called only from the kernels (compiled into them)
    found = {name: d for name, d in vars(kernels).items() if isinstance(d, Dispatcher) and name not in helpers}
    assert len(found) >= 7
    assert {name for name, d in found.items() if not d.signatures} == set()


def test_reference_selection_covers_the_side_a_fast_turn_looks_to():
    """A camera turning right fast: most kept keyframes look 14 deg left of the current view (with the
    better baselines); two older ones look 14 deg right. The chosen references must see every pixel
    that some kept view sees, twice where two do; the best-scored views alone leave the right side
    unmatched (the rule before: no depth there)."""
    from embodiedsplat.depth.mvs import StereoView

    gray = torch.zeros(120, 160)
    kept = [StereoView(gray, torch.from_numpy(pose_at(-0.1 - 0.02 * i, -14.0)), K) for i in range(6)]
    kept += [StereoView(gray, torch.from_numpy(pose_at(x, 14.0)), K) for x in (0.05, 0.07)]
    pose, depth = torch.from_numpy(pose_at(0.0, 0.0)), 2.0
    u, v = np.meshgrid(np.linspace(0, 159, 17), np.linspace(0, 119, 13))
    X = np.stack([(u - K.cx) / K.fx * depth, (v - K.cy) / K.fy * depth, np.full_like(u, depth), np.ones_like(u)])
    X = X.reshape(4, -1)

    def sees(view):  # [P] bool: the grid point at ``depth`` projects inside ``view``
        p = np.linalg.inv(view.pose.numpy()) @ X
        uu, vv = p[0] / p[2] * K.fx + K.cx, p[1] / p[2] * K.fy + K.cy
        return (p[2] > 0) & (uu > -0.5) & (uu < 159.5) & (vv > -0.5) & (vv < 119.5)

    candidates = sum(sees(view).astype(int) for view in kept)
    right_only = ~sum(sees(view) for view in kept[:6]).astype(bool) & sees(kept[6]) & sees(kept[7])
    assert right_only.mean() > 0.15 and (candidates > 0).mean() > 0.9
    chosen = {}
    for rule in ("coverage", "score"):
        stereo = PlaneSweepStereo(references=4, select=rule)
        stereo.views.extend(kept)
        chosen[rule] = stereo.select_references(pose, K, 120, 160, depth)
        assert len(chosen[rule]) == 4
    count = sum(sees(view).astype(int) for view in chosen["coverage"])
    assert (count[right_only] == 2).all()                     # both views of the right side are used
    assert (count >= np.minimum(candidates, 2)).mean() > 0.95  # and two views nearly everywhere else
    assert sum(sees(view).astype(int) for view in chosen["score"])[right_only].max() == 0
    # a fast turn passes many keyframes: the default keeps 32 as candidates
    assert PlaneSweepStereo().views.maxlen == 32
    with pytest.raises(ConfigError) as e:
        PlaneSweepStereo(select="newest")
    assert e.value.field == "select"
