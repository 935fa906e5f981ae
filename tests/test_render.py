"""Rasterizer tests: analytic cases and a float64 brute-force per-pixel reference (no tiles)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from embodiedsplat.errors import ConfigError, FrameError
from embodiedsplat.frame import Intrinsics
from embodiedsplat.render import RenderError, gsplat_available, render, render_view

BACKENDS = ["numba", "torch"]
EYE = torch.eye(4, dtype=torch.float64)


# ----------------------------------------------------------------------------------------------
# float64 brute-force reference: every Gaussian against every pixel, sorted by depth, no tiles
# ----------------------------------------------------------------------------------------------
def _rotation(q: np.ndarray) -> np.ndarray:
    """(w, x, y, z) -> R via R = (w^2 - v.v) I + 2 v v^T + 2 w [v]_x (a different formula on purpose)."""
    q = q / np.linalg.norm(q)
    w, v = q[0], q[1:]
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return (w * w - v @ v) * np.eye(3) + 2 * np.outer(v, v) + 2 * w * vx


def reference(means, quats, scales, opac, colors, c2w, K, W, H, bg=(0, 0, 0), values=None, topk=5,
              near=0.01, far=100.0):
    """Returns dict(rgb, depth, alpha, values, ids, ambiguous) in float64.

    ``ambiguous`` marks pixels where some Gaussian sits within 1e-4 (relative) of a discrete
    decision (footprint edge, alpha = 1/255, T = 1e-4): float32 may legitimately decide otherwise.
    """
    f64 = lambda x: np.asarray(x.detach().cpu().numpy() if torch.is_tensor(x) else x, np.float64)  # noqa: E731
    means, quats, scales, opac, colors = map(f64, (means, quats, scales, opac, colors))
    c2w = f64(c2w)
    Wc = np.linalg.inv(c2w)
    Rw, tw = Wc[:3, :3], Wc[:3, 3]
    fx, fy, cx, cy = K.fx, K.fy, K.cx, K.cy
    M = means.shape[0]
    ys, xs = np.mgrid[0:H, 0:W]
    pix = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)  # [P, 2]
    P = pix.shape[0]
    T = np.ones(P)
    done = np.zeros(P, bool)
    rgb = np.zeros((P, 3))
    dep = np.zeros(P)
    wts = np.zeros((P, M))
    amb = np.zeros(P, bool)
    cam = means @ Rw.T + tw
    order = np.argsort(cam[:, 2], kind="stable")
    tanx, tany = 0.5 * W / fx, 0.5 * H / fy
    for i in order:
        x, y, z = cam[i]
        if not near < z < far or opac[i] <= 1 / 255:
            continue
        R = _rotation(quats[i])
        S = np.diag(scales[i])
        Sigma = R @ S @ S.T @ R.T
        u = np.clip(x / z, -(cx / fx + 0.3 * tanx), (W - cx) / fx + 0.3 * tanx)
        v = np.clip(y / z, -(cy / fy + 0.3 * tany), (H - cy) / fy + 0.3 * tany)
        J = np.array([[fx / z, 0, -fx * u / z], [0, fy / z, -fy * v / z]])
        cov = J @ Rw @ Sigma @ Rw.T @ J.T + 0.3 * np.eye(2)
        if np.linalg.det(cov) <= 0:
            continue
        mu = np.array([fx * x / z + cx, fy * y / z + cy])
        d = pix - mu
        q = np.einsum("pi,ij,pj->p", d, np.linalg.inv(cov), d)
        r2 = min(9.0, 2 * math.log(255 * opac[i]))
        a = np.minimum(0.99, opac[i] * np.exp(-0.5 * q))
        use = (q <= r2) & (a >= 1 / 255) & ~done
        test = T * (1 - a)
        live = ~done
        amb |= live & ((np.abs(q - r2) < 1e-4 * r2) | (np.abs(a - 1 / 255) < 1e-4 / 255))
        amb |= live & use & (np.abs(test - 1e-4) < 1e-8)
        stop = use & (test < 1e-4)
        inc = use & ~stop
        w = np.where(inc, a * T, 0.0)
        rgb += w[:, None] * colors[i]
        dep += w * z
        wts[:, i] = w
        T = np.where(inc, test, T)
        done |= stop
    alpha = 1 - T
    out = {
        "rgb": (rgb + T[:, None] * np.asarray(bg, np.float64)).reshape(H, W, 3),
        "depth": np.where(alpha > 0, dep / np.maximum(alpha, 1e-300), 0).reshape(H, W),
        "alpha": alpha.reshape(H, W),
        "ambiguous": amb.reshape(H, W),
    }
    if values is not None:
        vals = f64(values)
        vals = vals[:, None] if vals.ndim == 1 else vals
        # top-k by weight, ties -> front-most (depth order)
        rank = np.empty(M, int)
        rank[order] = np.arange(M)
        idx = np.lexsort((np.broadcast_to(rank, wts.shape), -wts), axis=1)[:, :topk]  # [P, k]
        kw = np.take_along_axis(wts, idx, 1)
        ids = np.where(kw > 0, idx, -1)
        wn = kw / np.maximum(kw.sum(1, keepdims=True), 1e-300)
        out["values"] = (wn[..., None] * vals[np.maximum(ids, 0)] * (ids >= 0)[..., None]).sum(1).reshape(H, W, -1)
        out["ids"] = ids.reshape(H, W, topk)
    return out


def random_scene(seed: int, M: int):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(M, 3, generator=g, dtype=torch.float64) * torch.tensor([1.2, 0.9, 0.8]) + torch.tensor(
        [0.0, 0.0, 3.0]
    )
    means[: M // 10, 2] = -1.0 + torch.rand(M // 10, generator=g)  # a few behind the camera
    quats = torch.randn(M, 4, generator=g)
    quats = quats / quats.norm(dim=1, keepdim=True)
    scales = torch.exp(torch.randn(M, 3, generator=g) * 0.7) * 0.06
    opac = torch.rand(M, generator=g) * 0.97 + 0.02
    colors = torch.rand(M, 3, generator=g)
    # camera: small random rotation and translation around the identity
    axis = torch.randn(3, generator=g, dtype=torch.float64)
    angle = 0.25 * torch.rand(1, generator=g, dtype=torch.float64)
    Kx = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]) / axis.norm()
    R = torch.eye(3, dtype=torch.float64) + torch.sin(angle) * Kx + (1 - torch.cos(angle)) * Kx @ Kx
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3] = R
    pose[:3, 3] = 0.2 * torch.randn(3, generator=g, dtype=torch.float64)
    return means.float(), quats, scales, opac, colors, pose


def rel_err(a: torch.Tensor, b: np.ndarray, mask: np.ndarray) -> float:
    a = a.double().numpy()
    if a.ndim == 3:
        mask = mask[..., None].repeat(a.shape[2], 2)
    return float(np.abs(a - b)[mask].max() / max(np.abs(b).max(), 1e-12))


# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_single_gaussian_centre_and_footprint(backend):
    K = Intrinsics(100.0, 100.0, 32.0, 24.0)
    z, s, o = 2.0, 0.04, 0.7
    col = torch.tensor([[1.0, 0.5, 0.25]])
    bg = (0.1, 0.2, 0.3)
    out = render(
        torch.tensor([[0.0, 0.0, z]]), torch.tensor([[1.0, 0, 0, 0]]), torch.tensor([[s, s, s]]),
        torch.tensor([o]), col, EYE, K, 64, 48, background=bg, backend=backend,
    )
    expect = o * col[0] + (1 - o) * torch.tensor(bg)
    assert torch.allclose(out.rgb[24, 32], expect, atol=1e-6)
    assert out.alpha[24, 32] == pytest.approx(o, abs=1e-6)
    assert out.depth[24, 32] == pytest.approx(z, abs=1e-5)
    # isotropic footprint: alpha(d) = o exp(-d^2 / (2 (sigma_px^2 + 0.3)))
    var = (100 * s / z) ** 2 + 0.3
    for dx in (1, 2, 4):
        assert out.alpha[24, 32 + dx] == pytest.approx(o * math.exp(-0.5 * dx * dx / var), rel=1e-5)
        assert out.alpha[24 + dx, 32] == pytest.approx(o * math.exp(-0.5 * dx * dx / var), rel=1e-5)
    # outside the 3-sigma ellipse nothing is drawn; background stays
    r = 3 * math.sqrt(var)
    assert out.alpha[24, 32 + math.ceil(r) + 1] == 0
    assert torch.allclose(out.rgb[0, 0], torch.tensor(bg))
    assert out.depth[0, 0] == 0
    # a fully opaque Gaussian is clamped to alpha 0.99 (3DGS), so the background still shows a little
    out = render(
        torch.tensor([[0.0, 0.0, z]]), torch.tensor([[1.0, 0, 0, 0]]), torch.tensor([[s, s, s]]),
        torch.tensor([1.0]), col, EYE, K, 64, 48, background=bg, backend=backend,
    )
    assert out.alpha[24, 32] == pytest.approx(0.99, abs=1e-6)
    assert torch.allclose(out.rgb[24, 32], 0.99 * col[0] + 0.01 * torch.tensor(bg), atol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_anisotropic_footprint_follows_covariance(backend):
    K = Intrinsics(100.0, 100.0, 32.0, 32.0)
    means = torch.tensor([[0.0, 0.0, 2.0]])
    scales = torch.tensor([[0.2, 0.03, 0.03]])  # long along local x
    args = dict(width=64, height=64, backend=backend)

    def spread(q):
        out = render(means, q, scales, torch.tensor([0.9]), torch.ones(1, 3), EYE, K, **args)
        mask = out.alpha > 0.05
        ys, xs = torch.nonzero(mask, as_tuple=True)
        return (xs.max() - xs.min()).item(), (ys.max() - ys.min()).item()

    wx, wy = spread(torch.tensor([[1.0, 0, 0, 0]]))
    assert wx > 3 * wy  # elongated along image x
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    wx2, wy2 = spread(torch.tensor([[c, 0, 0, s]]))  # 90 degrees about the optical axis
    assert wy2 > 3 * wx2
    # 45 degrees: the footprint lies along the image diagonal (x right, y down)
    c, s = math.cos(math.pi / 8), math.sin(math.pi / 8)
    out = render(means, torch.tensor([[c, 0, 0, s]]), scales, torch.tensor([0.9]), torch.ones(1, 3), EYE, K, **args)
    assert out.alpha[32 + 8, 32 + 8] > 0.2 and out.alpha[32 - 8, 32 + 8] < 1e-3


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_gaussians_composite_in_depth_order(backend):
    K = Intrinsics(80.0, 80.0, 20.0, 15.0)
    means = torch.tensor([[0.0, 0.0, 3.0], [0.01, 0.0, 2.0]])  # second is in front
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2)
    scales = torch.tensor([[0.1, 0.1, 0.1], [0.08, 0.08, 0.08]])
    opac = torch.tensor([0.8, 0.6])
    colors = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    a = render(means, quats, scales, opac, colors, EYE, K, 40, 30, backend=backend)
    p = torch.tensor([1, 0])
    b = render(means[p], quats[p], scales[p], opac[p], colors[p], EYE, K, 40, 30, backend=backend)
    for name in ("rgb", "depth", "alpha"):
        assert torch.equal(getattr(a, name), getattr(b, name))
    ref = reference(means, quats, scales, opac, colors, EYE, K, 40, 30)
    assert np.abs(a.rgb.numpy() - ref["rgb"]).max() < 1e-5
    # the front (red) one dominates the centre and the depth lies between, nearer the front
    r, _, bl = a.rgb[15, 21].tolist()
    assert r > bl > 0
    assert 2.0 < a.depth[15, 20].item() < 2.5


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_scenes_match_float64_reference(seed, backend):
    M = 120
    means, quats, scales, opac, colors, pose = random_scene(seed, M)
    W, H = 61, 45  # not multiples of the tile size
    K = Intrinsics(55.0 + seed, 52.0, 29.3, 23.1)
    bg = (0.3, 0.1, 0.9)
    vals = torch.rand(M, 4, generator=torch.Generator().manual_seed(seed + 100))
    out = render(means, quats.float(), scales.float(), opac.float(), colors.float(), pose, K, W, H,
                 background=bg, gaussian_values=vals, backend=backend)
    ref = reference(means, quats, scales, opac, colors, pose, K, W, H, bg, vals)
    ok = ~ref["ambiguous"]
    assert ok.mean() > 0.97
    assert ref["alpha"].max() > 0.9 and (ref["alpha"] == 0).any()  # a real scene: covered and empty parts
    assert rel_err(out.rgb, ref["rgb"], ok) < 1e-4
    assert rel_err(out.alpha, ref["alpha"], ok) < 1e-4
    solid = ok & (ref["alpha"] > 0.05)
    assert rel_err(out.depth, ref["depth"], solid) < 1e-4
    assert (out.depth.numpy()[ref["alpha"] == 0] == 0).all()
    assert rel_err(out.values, ref["values"], ok) < 1e-4
    assert (out.topk_ids.numpy()[ok] == ref["ids"][ok]).mean() > 0.999


@pytest.mark.parametrize("backend", BACKENDS)
def test_topk_heatmap_and_labels_match_reference(backend):
    M = 80
    means, quats, scales, opac, colors, pose = random_scene(7, M)
    K = Intrinsics(60.0, 60.0, 24.0, 20.0)
    g = torch.Generator().manual_seed(5)
    scores = torch.rand(M, generator=g) * 2 - 1  # one text query's cosine similarities
    probs = torch.softmax(torch.randn(M, 6, generator=g) * 3, dim=1)  # class probabilities
    for topk in (1, 3, 5):
        out = render(means, quats, scales, opac, colors, pose, K, 48, 40,
                     gaussian_values=scores, topk=topk, backend=backend)
        ref = reference(means, quats, scales, opac, colors, pose, K, 48, 40, values=scores, topk=topk)
        ok = ~ref["ambiguous"]
        assert out.values.shape == (40, 48, 1) and out.heatmap.shape == (40, 48)
        assert np.abs(out.heatmap.numpy() - ref["values"][..., 0])[ok].max() < 1e-5
        assert out.topk_ids.shape == (40, 48, topk)
    out = render(means, quats, scales, opac, colors, pose, K, 48, 40, gaussian_values=probs, backend=backend)
    ref = reference(means, quats, scales, opac, colors, pose, K, 48, 40, values=probs)
    ok = ~ref["ambiguous"]
    ref_labels = np.where(ref["ids"][..., 0] >= 0, ref["values"].argmax(-1), -1)
    assert (out.labels.numpy() == ref_labels)[ok].mean() > 0.999
    assert (out.labels == -1).any() and (out.labels >= 0).any()
    # renormalised weights: every covered pixel's values sum to 1 for probability inputs
    covered = out.topk_ids[..., 0] >= 0
    assert torch.allclose(out.values.sum(-1)[covered], torch.ones(()), atol=1e-5)
    # and the raw weights are the rendering weights: they sum to <= alpha
    assert (out.topk_weights.sum(-1) <= out.alpha + 1e-6).all()
    # Gaussians without semantics (all-zero probabilities) give no label, not class 0
    out = render(means, quats, scales, opac, colors, pose, K, 48, 40, gaussian_values=torch.zeros(M, 6),
                 backend=backend)
    assert (out.labels == -1).all()


def test_backends_agree_on_a_larger_scene():
    means, quats, scales, opac, colors, pose = random_scene(11, 3000)
    K = Intrinsics(150.0, 150.0, 79.5, 59.5)
    a = render(means, quats, scales, opac, colors, pose, K, 160, 120, backend="numba", gaussian_values=colors)
    b = render(means, quats, scales, opac, colors, pose, K, 160, 120, backend="torch", gaussian_values=colors)
    for name in ("rgb", "alpha", "values"):
        diff = (getattr(a, name) - getattr(b, name)).abs()
        assert diff.mean() < 1e-5 and (diff > 1e-3).float().mean() < 1e-3


@pytest.mark.parametrize("backend", BACKENDS)
def test_early_termination_stops_at_saturation(backend):
    M = 40
    K = Intrinsics(50.0, 50.0, 16.0, 16.0)
    means = torch.zeros(M, 3)
    means[:, 2] = torch.linspace(1.0, 5.0, M).flip(0)  # array order back to front
    out = render(means, torch.tensor([[1.0, 0, 0, 0]]).repeat(M, 1), torch.full((M, 3), 0.5),
                 torch.full((M,), 0.9), torch.rand(M, 3), EYE, K, 32, 32,
                 gaussian_values=torch.arange(M).float(), topk=5, backend=backend)
    # 0.9-opaque layers: T = 0.1^k, stop before T < 1e-4 -> exactly 4 layers (T = 1e-4 is kept)
    # float32 0.1^4 may land on either side of 1e-4: 3 or 4 layers are both 3DGS-correct
    a = out.alpha[16, 16].item()
    assert a == pytest.approx(1 - 1e-3, abs=1e-6) or a == pytest.approx(1 - 1e-4, abs=1e-6)
    ids = out.topk_ids[16, 16].tolist()
    assert ids[0] == M - 1 and set(ids[:3]) == {M - 1, M - 2, M - 3} and ids[-1] == -1


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_and_culled_scenes_give_background(backend):
    K = Intrinsics(50.0, 50.0, 16.0, 12.0)
    bg = (0.5, 0.25, 1.0)
    e = torch.zeros(0, 3)
    out = render(e, torch.zeros(0, 4), e, torch.zeros(0), e, EYE, K, 33, 25, background=bg, backend=backend)
    assert out.rgb.shape == (25, 33, 3) and torch.allclose(out.rgb, torch.tensor(bg).expand(25, 33, 3))
    assert (out.alpha == 0).all() and (out.depth == 0).all()
    means = torch.tensor([[0.0, 0.0, -2.0], [0.0, 0.0, 200.0], [50.0, 0.0, 1.0], [0.0, 0.0, 2.0]])
    q = torch.tensor([[1.0, 0, 0, 0]]).repeat(4, 1)
    s = torch.full((4, 3), 0.05)
    opac = torch.tensor([0.9, 0.9, 0.9, 0.001])  # behind, beyond far, off-screen, invisible
    out = render(means, q, s, opac, torch.ones(4, 3), EYE, K, 33, 25, background=bg, backend=backend,
                 gaussian_values=torch.ones(4))
    assert (out.alpha == 0).all() and (out.labels == -1).all() and (out.values == 0).all()


def test_render_view_and_float64_inputs():
    means, quats, scales, opac, colors, pose = random_scene(3, 50)

    class View:
        pass

    v = View()
    v.means, v.quats, v.scales, v.opacities, v.colors = means, quats, scales, opac, colors
    a = render_view(v, pose, Intrinsics(40.0, 40.0, 20.0, 15.0), 40, 30)
    b = render(means.double(), quats.double(), scales.double(), opac.double(), colors.double(), pose,
               Intrinsics(40.0, 40.0, 20.0, 15.0), 40, 30)
    assert a.rgb.dtype == torch.float32 and (a.rgb - b.rgb).abs().max() < 1e-4
    with pytest.raises(RenderError, match="means"):
        render_view(object(), pose, Intrinsics(40.0, 40.0, 20.0, 15.0), 40, 30)


def test_inputs_are_checked():
    means, quats, scales, opac, colors, pose = random_scene(4, 20)
    K = Intrinsics(40.0, 40.0, 20.0, 15.0)
    ok = dict(cam_to_world=pose, intrinsics=K, width=40, height=30)

    def call(**kw):
        args = dict(means=means, quats=quats, scales=scales, opacities=opac, colors=colors) | ok | kw
        return render(**args)

    cases = [
        (dict(means=means[:, :2]), RenderError, "means"),
        (dict(quats=quats[:5]), RenderError, "quats"),
        (dict(scales=-scales), RenderError, "scales"),
        (dict(opacities=opac * 10 - 5), RenderError, "opacities"),
        (dict(colors=colors.clone().fill_(float("nan"))), RenderError, "colors"),
        (dict(quats=torch.zeros_like(quats)), RenderError, "quats"),
        (dict(means=means.long()), RenderError, "means"),
        (dict(means=means.numpy()), RenderError, "means"),
        (dict(width=0), RenderError, "width"),
        (dict(height=2.5), RenderError, "height"),
        (dict(intrinsics=(40, 40, 20, 15)), RenderError, "intrinsics"),
        (dict(cam_to_world=torch.ones(4, 4)), FrameError, "cam_to_world"),
        (dict(near=0.0), RenderError, "near"),
        (dict(far=0.001), RenderError, "far"),
        (dict(background=(1, 2)), RenderError, "background"),
        (dict(backend="opengl"), ConfigError, "backend"),
        (dict(gaussian_values=torch.ones(3)), RenderError, "gaussian_values"),
        (dict(gaussian_values=torch.ones(20), topk=0), RenderError, "topk"),
    ]
    for kw, err, field in cases:
        with pytest.raises(err) as info:
            call(**kw)
        assert info.value.field == field, (kw, info.value)
    if not gsplat_available():
        with pytest.raises(ConfigError, match="gsplat"):
            call(backend="gsplat")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_torch_backend_on_cuda_matches_cpu():
    means, quats, scales, opac, colors, pose = random_scene(21, 2000)
    K = Intrinsics(120.0, 120.0, 63.5, 47.5)
    cpu = render(means, quats, scales, opac, colors, pose, K, 128, 96, gaussian_values=colors)
    cu = [t.cuda() for t in (means, quats, scales, opac, colors)]
    gpu = render(*cu, pose, K, 128, 96, gaussian_values=colors.cuda(), backend="torch")
    assert gpu.rgb.is_cuda
    for name in ("rgb", "alpha", "values"):
        diff = (getattr(gpu, name).cpu() - getattr(cpu, name)).abs()
        assert diff.mean() < 1e-4 and (diff > 1e-2).float().mean() < 1e-3


@pytest.mark.skipif(not gsplat_available(), reason="needs CUDA and gsplat")
def test_gsplat_backend_matches_torch_path():
    means, quats, scales, opac, colors, pose = random_scene(22, 2000)
    K = Intrinsics(120.0, 120.0, 63.5, 47.5)
    cu = [t.cuda() for t in (means, quats, scales, opac, colors)]
    ref = render(*cu, pose, K, 128, 96, backend="torch")
    gs = render(*cu, pose, K, 128, 96, backend="gsplat")
    # gsplat clamps alpha at 0.999 and cuts with a square 3-sigma box: small differences at edges
    for name in ("rgb", "alpha"):
        diff = (getattr(gs, name) - getattr(ref, name)).abs()
        assert diff.mean() < 5e-3 and diff.max() < 0.1
    solid = (ref.alpha > 0.5) & (gs.alpha > 0.5)
    assert ((gs.depth - ref.depth).abs()[solid] / ref.depth[solid]).mean() < 1e-2


def test_concurrent_renders_from_threads_match_serial():
    from concurrent.futures import ThreadPoolExecutor

    scenes = [random_scene(30 + i, 400) for i in range(4)]
    K = Intrinsics(60.0, 60.0, 31.5, 23.5)

    def one(sc):
        return render(*sc[:5], sc[5], K, 64, 48, gaussian_values=sc[4]).values

    serial = [one(sc) for sc in scenes]
    with ThreadPoolExecutor(4) as pool:
        threaded = list(pool.map(one, scenes * 2))
    for i, v in enumerate(threaded):
        assert torch.equal(v, serial[i % 4])


@pytest.mark.parametrize("backend", BACKENDS)
def test_array_order_and_memory_layout_do_not_matter(backend):
    means, quats, scales, opac, colors, pose = random_scene(40, 300)
    K = Intrinsics(60.0, 60.0, 31.5, 23.5)
    a = render(means, quats, scales, opac, colors, pose, K, 64, 48, gaussian_values=colors, backend=backend)
    perm = torch.randperm(300, generator=torch.Generator().manual_seed(1))
    # permuted rows, stored as non-contiguous column slices of wider tensors
    wide = torch.cat([means[perm], quats[perm], scales[perm], opac[perm, None], colors[perm]], dim=1).T.contiguous().T
    m, q, s, o, c = wide[:, 0:3], wide[:, 3:7], wide[:, 7:10], wide[:, 10], wide[:, 11:14]
    assert not m.is_contiguous()
    b = render(m, q, s, o, c, pose, K, 64, 48, gaussian_values=c, backend=backend)
    for name in ("rgb", "depth", "alpha", "values"):
        assert torch.allclose(getattr(a, name), getattr(b, name), atol=1e-6)
    assert torch.equal(perm[b.topk_ids.clamp_min(0)] * (b.topk_ids >= 0) - (b.topk_ids < 0).long(), a.topk_ids)


def test_depth_ties_and_tile_crossing_splats_match_reference():
    """The numba rasteriser sorts once by depth and bins by tile: splats that cross tile borders,
    many exactly equal depths (ties keep array order) and saturated pixels still give each pixel
    the float64 brute-force sequence (composite order and top-k ids included)."""
    M = 400
    g = torch.Generator().manual_seed(21)
    means = torch.rand(M, 3, generator=g) * torch.tensor([3.0, 2.2, 0.0]) - torch.tensor([1.5, 1.1, 0.0])
    means[:, 2] = 2.0 + 0.5 * torch.randint(0, 4, (M,), generator=g).float()  # 4 depths: ties everywhere
    quats = torch.randn(M, 4, generator=g)
    scales = torch.exp(torch.randn(M, 3, generator=g) * 0.5) * 0.25  # footprints of ~5-60 px: many cross tiles
    opac = torch.rand(M, generator=g) * 0.9 + 0.05
    colors = torch.rand(M, 3, generator=g)
    vals = torch.rand(M, generator=g)
    K = Intrinsics(40.0, 40.0, 37.3, 26.8)
    W, H = 75, 53  # 5 x 4 tiles, partial ones at the right and bottom
    out = render(means, quats, scales, opac, colors, EYE, K, W, H, gaussian_values=vals, backend="numba")
    ref = reference(means, quats, scales, opac, colors, EYE, K, W, H, values=vals)
    ok = ~ref["ambiguous"]
    assert ok.mean() > 0.95 and (ref["alpha"] > 0.999).mean() > 0.2  # saturated pixels: early termination
    assert rel_err(out.rgb, ref["rgb"], ok) < 1e-4
    assert rel_err(out.alpha, ref["alpha"], ok) < 1e-4
    assert rel_err(out.values, ref["values"], ok) < 1e-4
    assert (out.topk_ids.numpy()[ok] == ref["ids"][ok]).mean() > 0.999


def test_simd_step_exp_accuracy_and_rules():
    """The numba compositing step's polynomial exp stays within 3e-7 (relative) of float64 exp over
    the whole footprint range, is exact at q = 0, and applies the footprint / alpha / stop rules
    lane by lane (a wrong reduction constant or lane order breaks one of these)."""
    numba = pytest.importorskip("numba")
    from embodiedsplat.render import cpu

    f32 = np.float32

    @numba.njit
    def step(buf, px0, mx, dy, o, rr, row):
        return cpu._row_lanes(buf, 0, px0, mx, dy, f32(1.0), f32(0.0), f32(0.0), o, rr,
                              f32(1.0), f32(1.0), f32(1.0), f32(2.0), row)

    mxs = np.linspace(-6.4, 0.0, 4001).astype(np.float32)  # dx = lane - mx in [0, 13.4]: q = dx^2 up to 180
    got, q = [], []
    for mx in mxs:
        buf = np.zeros(cpu._B_SIZE, np.float32)
        buf[cpu._B_T:cpu._B_T + 256] = 1.0
        buf[cpu._B_K:cpu._B_K + 256] = -1.0
        step(buf, f32(0.0), mx, f32(0.0), f32(0.5), f32(1e9), 0xFF)
        dx = np.arange(8, dtype=np.float32) - mx
        q.append(dx * dx)
        got.append(buf[cpu._B_W:cpu._B_W + 8] / f32(0.5))  # w = alpha * T = 0.5 exp(-q/2) (T = 1)
    q, got = np.concatenate(q).astype(np.float64), np.concatenate(got).astype(np.float64)
    want = np.exp(np.maximum(-0.5 * q, -20.0))
    assert np.abs(got / want - 1).max() < 3e-7
    assert got[q == 0].size > 0 and (got[q == 0] == 1.0).all()

    # rules: lane l at dx = l, o = 0.9, rr = 9 (3 sigma): lanes 0-3 inside (q = 0, 1, 4, 9), 4-7 outside;
    # lane 1 is masked off by the row bits; T = 1.05e-4 on lane 2 makes it stop instead of adding.
    buf = np.zeros(cpu._B_SIZE, np.float32)
    buf[cpu._B_T:cpu._B_T + 256] = 1.0
    buf[cpu._B_T + 2] = 1.05e-4
    buf[cpu._B_K:cpu._B_K + 256] = -1.0
    m = step(buf, f32(0.0), f32(0.0), f32(0.0), f32(0.9), f32(9.0), 0xFF & ~0b10)
    stop, added = m & 0xFF, m >> 8
    assert stop == 0b100 and added == 0b1001
    alpha0, alpha3 = 0.9, 0.9 * math.exp(-4.5)
    np.testing.assert_allclose(buf[cpu._B_T:cpu._B_T + 4], [1 - alpha0, 1, 1.05e-4, 1 - alpha3], rtol=1e-6)
    np.testing.assert_allclose(buf[cpu._B_Z:cpu._B_Z + 4], [2 * alpha0, 0, 0, 2 * alpha3], rtol=1e-6)


def test_numba_thread_count_does_not_change_the_render():
    """The binning passes run in chunks per thread: 1 and 2 threads give the same bits."""
    numba = pytest.importorskip("numba")
    means, quats, scales, opac, colors, pose = random_scene(5, 3000)
    vals = torch.rand(3000, generator=torch.Generator().manual_seed(1))
    K = Intrinsics(60.0, 60.0, 47.5, 35.5)
    before = numba.get_num_threads()
    outs = []
    try:
        for n in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(n)
            outs.append(render(means, quats, scales, opac, colors, pose, K, 97, 71, gaussian_values=vals,
                               backend="numba"))
    finally:
        numba.set_num_threads(before)
    a, b = outs
    for name in ("rgb", "depth", "alpha", "values", "topk_ids", "topk_weights"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
