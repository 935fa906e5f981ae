"""Speed-ups of the default perception that keep its output: the ONNX Runtime crop classifier (the same network
as torch's, and the fallback to torch) and the exact shortcuts in the segmenter and the crop selection."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from embodiedsplat.errors import ConfigError
from embodiedsplat.perception import conse as conse_module
from embodiedsplat.perception import create_perception
from embodiedsplat.perception.onnx_classifier import OrtCropClassifier, onnxruntime_available

needs_ort = pytest.mark.skipif(not onnxruntime_available(), reason="needs onnx and onnxruntime ('.[perception]')")


@pytest.fixture(scope="module")
def cache_dir(conse_cache_dir):
    return conse_cache_dir


@pytest.fixture(scope="module")
def model(cache_dir):
    return conse_module.EfficientNetLite0()


def _torch_logits(model, x):
    with torch.inference_mode():
        return model.classify(model.features(x).mean(dim=(2, 3)))


def _close(got, want):
    assert got.shape == want.shape
    assert (got - want).abs().max() < 1e-3 * want.abs().max(), (got - want).abs().max()
    assert F.cosine_similarity(got, want).min() > 0.99999


@needs_ort
def test_onnx_graph_matches_the_torch_network_on_random_crops(model):
    """Even (96, 224: the zero-extended stride-2 kernels), odd (75: TensorFlow's asymmetric "same" pads) and
    small (32) sides, batches of 1 and several, one session per side."""
    g = torch.Generator().manual_seed(0)
    ort = OrtCropClassifier(model)
    for b, s in ((5, 96), (1, 96), (1, 75), (2, 224), (3, 32)):
        x = torch.rand(b, 3, s, s, generator=g)
        _close(ort.logits(x), _torch_logits(model, x))
    assert sorted(ort._sessions) == [(32, torch.get_num_threads()), (75, torch.get_num_threads()),
                                     (96, torch.get_num_threads()), (224, torch.get_num_threads())]
    with pytest.raises(ValueError, match="crops"):
        ort.logits(torch.rand(1, 3, 96, 64))


@needs_ort
def test_onnx_graph_matches_the_torch_network_on_kitchen_crops(model, redkitchen_dir):
    """The segment crops of real 7-Scenes frames (what the default perception classifies): same logits, and
    the same top class wherever torch's top class leads the runner-up clearly (no near-ties compared)."""
    from embodiedsplat.datasets import SevenScenesDataset
    from embodiedsplat.perception import GeometricSegmenter
    from embodiedsplat.perception.pooling import crop_boxes, instance_boxes

    ds = SevenScenesDataset(redkitchen_dir)
    ort = OrtCropClassifier(model)
    seg = GeometricSegmenter()
    for i in (0, 500):
        frame = ds[i]
        ids = seg.segment(frame)
        img = frame.rgb.permute(2, 0, 1).float() / 255
        crops = crop_boxes(img, instance_boxes(ids, int(ids.max()) + 1), 96, 0.1, square=True)
        want, got = _torch_logits(model, crops), ort.logits(crops)
        _close(got, want)
        top2 = want.topk(2, dim=1).values
        clear = top2[:, 0] - top2[:, 1] > 0.05
        assert clear.sum() >= 3
        assert torch.equal(got.argmax(1)[clear], want.argmax(1)[clear])


@needs_ort
def test_conse_default_uses_onnxruntime_and_keeps_the_features(cache_dir, redkitchen_dir):
    """``conse`` with crop_backend 'auto' runs the crops on onnxruntime and gives the features of the torch
    backend on kitchen frames (same segments, cosine >= 0.9999 per segment), structure prior included."""
    from embodiedsplat.datasets import SevenScenesDataset

    ds = SevenScenesDataset(redkitchen_dir)
    auto = create_perception("conse", cache_dir=str(cache_dir))
    ref = create_perception("conse", cache_dir=str(cache_dir), crop_backend="torch")
    assert auto.extractor.crop_backend == "onnxruntime" and ref.extractor.crop_backend == "torch"
    assert auto.space == ref.space
    for i in (0, 300, 660):
        a, r = auto.process(ds[i]), ref.process(ds[i])
        assert torch.equal(a.instance_ids, r.instance_ids)
        assert a.instance_features.shape == r.instance_features.shape and a.instance_features.shape[0] >= 8
        assert F.cosine_similarity(a.instance_features, r.instance_features).min() > 0.9999


def test_crop_backend_falls_back_to_torch_without_onnxruntime(cache_dir, monkeypatch):
    """Without onnx / onnxruntime, 'auto' is the torch network; asking for 'onnxruntime' is a clear error."""
    monkeypatch.setattr(conse_module, "onnxruntime_available", lambda: False)
    p = create_perception("conse-crops", cache_dir=str(cache_dir), crop_size=64)
    assert p.extractor.crop_backend == "torch" and p.extractor.crop_classifier is None
    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        _close(p.extractor.crop_logits(x), _torch_logits(p.extractor.model, x))
    with pytest.raises(ConfigError, match="crop_backend.*onnx"):
        create_perception("conse-crops", cache_dir=str(cache_dir), crop_backend="onnxruntime")
    with pytest.raises(ConfigError, match="crop_backend"):
        create_perception("conse-crops", cache_dir=str(cache_dir), crop_backend="tensorrt")


@needs_ort
def test_crop_backend_falls_back_when_onnxruntime_does_not_import(cache_dir, monkeypatch):
    """Installed but broken (the import fails at the first batch): 'auto' goes on with torch, same logits;
    an explicit 'onnxruntime' raises ConfigError instead of running something else."""
    def broken(self, crops):
        raise ImportError("libonnxruntime.so: cannot open shared object file")

    monkeypatch.setattr(OrtCropClassifier, "logits", broken)
    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(4))
    p = create_perception("conse-crops", cache_dir=str(cache_dir), crop_size=64)
    assert p.extractor.crop_backend == "onnxruntime"
    with torch.inference_mode():
        _close(p.extractor.crop_logits(x), _torch_logits(p.extractor.model, x))
    assert p.extractor.crop_backend == "torch" and p.extractor.crop_classifier is None
    strict = create_perception("conse-crops", cache_dir=str(cache_dir), crop_size=64, crop_backend="onnxruntime")
    with pytest.raises(ConfigError, match="does not import"):
        strict.extractor.crop_logits(x)


@needs_ort
def test_crop_backend_falls_back_at_creation_when_onnxruntime_does_not_import(cache_dir, monkeypatch):
    """The graph is built at creation (no seconds-long import at the first keyframe); a failing import there
    leaves 'auto' on torch and makes an explicit 'onnxruntime' a ConfigError at creation."""
    p = create_perception("conse-crops", cache_dir=str(cache_dir), crop_size=64)
    assert sorted(p.extractor.crop_classifier._graphs) == [64]

    def broken(self, size):
        raise ImportError("onnxruntime_pybind11_state: DLL load failed")

    monkeypatch.setattr(OrtCropClassifier, "prepare", broken)
    p = create_perception("conse-crops", cache_dir=str(cache_dir), crop_size=64)
    assert p.extractor.crop_backend == "torch" and p.extractor.crop_classifier is None
    with pytest.raises(ConfigError, match="does not import"):
        create_perception("conse-crops", cache_dir=str(cache_dir), crop_size=64, crop_backend="onnxruntime")

def _segment_reference(seg, frame):
    """The segmenter's former last step: fancy-index upsampling and a compact_labels pass at full resolution."""
    import numpy as np

    from embodiedsplat.perception import segmentation as S

    H, W = frame.height, frame.width
    s, rows, cols = S._working_grid(H, W, seg.max_side)
    captured = {}
    real = S._absorb_small

    def spy(*a, **k):
        captured["labels"] = out = real(*a, **k)
        return out

    S._absorb_small = spy
    try:
        fast = seg.segment(frame)
    finally:
        S._absorb_small = real
    d = frame.depth.numpy()
    valid_full = (d > seg.depth_min) & (d < seg.depth_max)
    ids = np.where(valid_full, captured["labels"][rows[:, None], cols[None, :]], -1)
    return fast, torch.from_numpy(S.compact_labels(ids))


@pytest.mark.parametrize("size", [(512, 384), (640, 480), (300, 200), (1000, 700)])
def test_segmenter_upsampling_without_compaction_is_exact(redkitchen_dir, size):
    """The labels come out 0..M-1 without the full-resolution compact_labels pass, and equal the former
    output, at working-grid factors 1, 2 and 4 and sizes that do not divide evenly."""
    import numpy as np
    from PIL import Image

    from embodiedsplat.datasets import SevenScenesDataset
    from embodiedsplat.frame import Frame
    from embodiedsplat.perception import GeometricSegmenter

    ds = SevenScenesDataset(redkitchen_dir)
    W, H = size
    for i in (0, 660):
        f = ds[i]
        rgb = np.asarray(Image.fromarray(f.rgb.numpy()).resize((W, H), Image.BILINEAR))
        depth = np.asarray(Image.fromarray(f.depth.numpy()).resize((W, H), Image.NEAREST)).astype(np.float32)
        frame = Frame(rgb, depth, f.intrinsics.scaled(W / f.width, H / f.height), f.pose)
        for seg in (GeometricSegmenter(), GeometricSegmenter(max_side=128)):
            fast, ref = _segment_reference(seg, frame)
            assert fast.dtype == torch.int64 and fast.shape == (H, W)
            assert torch.equal(fast, ref)
            m = int(fast.max()) + 1
            assert m >= 5 and torch.equal(torch.unique(fast[fast >= 0]), torch.arange(m))


def test_segment_areas_ignore_unlabelled_pixels():
    """The crop selection's per-segment areas equal a count of each id; -1 (and lower) pixels count nowhere."""
    from embodiedsplat.perception.pooling import segment_areas

    g = torch.Generator().manual_seed(5)
    ids = torch.randint(-1, 7, (40, 50), generator=g)
    ids[ids == 3] = -1  # a segment with no pixels left
    ids[0, :5] = -4
    before = ids.clone()
    got = segment_areas(ids, 8)
    want = torch.stack([(ids == m).sum() for m in range(8)])
    assert got.dtype == torch.int64 and torch.equal(got, want) and int(got[3]) == 0 and int(got[7]) == 0
    assert torch.equal(ids, before)  # the ids are not modified
    assert torch.equal(segment_areas(ids, 2), want[:2])


def _kitchen_frames(redkitchen_dir, indices, size=(512, 384)):
    import numpy as np
    from PIL import Image

    from embodiedsplat.datasets import SevenScenesDataset
    from embodiedsplat.frame import Frame

    ds = SevenScenesDataset(redkitchen_dir)
    W, H = size
    for i in indices:
        f = ds[i]
        rgb = np.asarray(Image.fromarray(f.rgb.numpy()).resize((W, H), Image.BILINEAR))
        depth = np.asarray(Image.fromarray(f.depth.numpy()).resize((W, H), Image.NEAREST)).astype(np.float32)
        yield Frame(rgb, depth, f.intrinsics.scaled(W / f.width, H / f.height), f.pose)


def _random_depth_frame(seed, H=240, W=320):
    """Planes at several depths and slants, a box, sensor-like noise and holes (a frame that has jumps,
    creases of both signs and invalid pixels)."""
    import numpy as np

    from embodiedsplat.frame import Frame, Intrinsics

    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    z = 1.0 + 2.5 * rng.random() + (u - W / 2) * 0.004 * rng.standard_normal() + (v - H / 2) * 0.004 * rng.random()
    z = np.where(u > W * rng.uniform(0.3, 0.7), z * rng.uniform(0.6, 0.9), z)  # a depth step
    box = (abs(u - W * 0.4) < 30) & (abs(v - H * 0.6) < 25)
    z = np.where(box, z - 0.3 + 0.01 * np.abs(u - W * 0.4), z)  # a wedge: convex and concave creases
    z = (z + rng.normal(0, 0.0005, z.shape) * z**2).astype(np.float32)
    z[rng.random(z.shape) < 0.005] = 0.0
    z[: H // 8, : W // 6] = 0.0
    z[-H // 8 :, -W // 6 :] = 12.0  # beyond depth_max
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    K = Intrinsics(fx=0.9 * W, fy=0.9 * W, cx=W / 2 - 0.5, cy=H / 2 + 0.25)
    return Frame(rgb, z, K, np.eye(4))


def test_segmenter_numba_kernels_equal_the_numpy_passes(redkitchen_dir):
    """The numba points / normals / edge kernels give bit-identical P, n, n_ok and edges, and the same labels,
    as the numpy passes they replace: on kitchen frames at two working grids and on random depth with several
    normal steps."""
    import numpy as np

    from embodiedsplat.perception import GeometricSegmenter

    frames = list(_kitchen_frames(redkitchen_dir, (0, 330, 660, 990)))
    frames += [_random_depth_frame(s) for s in range(4)]
    n_edges = []
    for j, frame in enumerate(frames):
        for seg in (GeometricSegmenter(), GeometricSegmenter(max_side=128, normal_step=1),
                    GeometricSegmenter(normal_step=3, crease_ref_depth=0.0, smooth=0)):
            H, W = frame.height, frame.width
            s = max(1, int(np.ceil(max(H, W) / seg.max_side)))
            d = frame.depth.numpy()
            vf = (d > seg.depth_min) & (d < seg.depth_max)
            valid = vf[::s, ::s]
            z = np.where(valid, d[::s, ::s], 0.0).astype(np.float32)
            got, want = seg._points_normals(z, valid, frame, s), seg._points_normals_numpy(z, valid, frame, s)
            for a, b in zip(got, want):
                assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
            e_got, e_want = seg._edges(z, valid, *got), seg._edges_numpy(z, valid, *want)
            assert e_got.dtype == bool and np.array_equal(e_got, e_want)
            n_edges.append(e_want.mean())
            ids = seg.segment(frame)
            ref = GeometricSegmenter(**{k: getattr(seg, k) for k in seg.__dataclass_fields__})
            ref._points_normals, ref._edges = ref._points_normals_numpy, ref._edges_numpy
            assert torch.equal(ids, ref.segment(frame))
    assert 0.02 < min(n_edges) and max(n_edges) < 0.9  # the frames have edges and surfaces


def test_split_kernel_equals_the_numpy_tests():
    """The split's per-pixel worktop / sink tests (numba) equal the numpy [n, F] expressions on random points
    around several fronts, a camera at a front's height (0 / 0 ray crossings) included."""
    import numpy as np

    from embodiedsplat.perception._seg_kernels import split_masks
    from embodiedsplat.perception.structure import split_masks_numpy

    rng = np.random.default_rng(3)
    for trial in range(6):
        n, F = 5000, int(rng.integers(1, 6))
        top = rng.uniform(0.8, 1.0, F)
        lo, hi = rng.uniform(-1, 0, F), rng.uniform(0.2, 1.5, F)
        h = rng.choice(top, n) + rng.uniform(-0.45, 0.15, n)
        behind = rng.uniform(-0.2, 0.8, (n, F))
        lat = rng.uniform(lo - 0.1, hi + 0.1, (n, F))
        hc = float(rng.choice([1.6, top[0]]))
        h[:50] = hc  # rays parallel to the top's plane
        off_cam = rng.uniform(-2.0, 0.1, F)
        args = (h, behind, lat, off_cam, top, lo, hi, hc, -0.02, 0.10, 0.7, 0.04, 0.35)
        got, want = split_masks(*args), split_masks_numpy(*args)
        for a, b in zip(got, want):
            assert a.dtype == bool and np.array_equal(a, b)
        assert 0 < want[0].sum() < n and (hc == top[0] or 0 < want[1].sum() < n)


def test_split_with_the_kernel_equals_the_numpy_split(redkitchen_dir, monkeypatch):
    """On kitchen frames (the structure prior learning its fronts online), the split with the numba kernel
    carves the same pixels into the same segments as with the numpy tests."""
    import numpy as np

    from embodiedsplat.perception import GeometricSegmenter
    from embodiedsplat.perception import structure as S

    gravity = np.loadtxt(redkitchen_dir / "gravity-direction.txt").tolist()
    prior, seg = S.StructurePrior(gravity=gravity), GeometricSegmenter()
    carved_any = 0
    for frame in _kitchen_frames(redkitchen_dir, range(0, 720, 40)):
        ids = seg.segment(frame)
        got = prior.split(frame, ids)
        with monkeypatch.context() as m:
            m.setattr(S, "split_masks", S.split_masks_numpy)
            want = prior.split(frame, ids)
        assert torch.equal(got[0], want[0]) and got[1] == want[1]
        carved_any += len(got[1])
        prior.label(frame, got[0], got[1])
    assert carved_any >= 3  # the kitchen's worktops were carved


def test_plane_fit_kernels_equal_the_numpy_fits(redkitchen_dir):
    """The structure prior's points / normals kernel gives bit-identical world points, normals and masks
    (kitchen and random depth), and its plane fits by the numba moment / inlier kernels give bit-identical means,
    eigenvalues, eigenvectors and inlier fractions, and identical labels, confidences and weights, as the
    bincount fits: on kitchen frames (the prior learning online, both priors fed the same frames) and on
    random point sets with tiny segments."""
    import numpy as np

    from embodiedsplat.perception import GeometricSegmenter
    from embodiedsplat.perception import structure as S

    gravity = np.loadtxt(redkitchen_dir / "gravity-direction.txt").tolist()
    fast, ref = S.StructurePrior(gravity=gravity), S.StructurePrior(gravity=gravity)
    ref._fit_kernel = False
    seg = GeometricSegmenter()
    labelled = set()
    for frame in _kitchen_frames(redkitchen_dir, range(0, 720, 60)):
        ids = seg.segment(frame)
        a, b = fast.label(frame, ids), ref.label(frame, ids)
        assert torch.equal(a.label, b.label) and torch.equal(a.confidence, b.confidence)
        assert torch.equal(a.weights, b.weights) and a.floor_height == b.floor_height
        labelled |= set(a.label[a.label >= 0].tolist())
    assert len(labelled) >= 4  # floor, wall, table, counter / cupboard...
    for frame in [_random_depth_frame(s) for s in range(3)] + list(_kitchen_frames(redkitchen_dir, (990,))):
        got, want = fast._points_normals(frame), ref._points_normals_numpy(frame)
        assert got[3] == want[3]  # the working-grid factor
        for x, y in zip(got[:3], want[:3]):
            assert x.dtype == y.dtype and np.array_equal(x, y)
        assert 0.2 < want[2].mean() < 0.95  # some pixels pass, holes and steps do not
    rng = np.random.default_rng(1)
    for M in (1, 7, 40):
        n = rng.integers(0, 400, M)
        n[0] = 2  # a segment below 3 points: identity covariance
        seg_ids = np.repeat(np.arange(M), n)
        N = len(seg_ids)
        pts = rng.normal(0, 1, (N, 3)) * [2.0, 1.0, 0.01] + rng.normal(0, 3, (M, 3))[seg_ids]
        pts[::7] += rng.normal(0, 0.5, pts[::7].shape)  # off-plane points (a rim, a mug)
        zc = rng.uniform(0.5, 4, N)
        starts = np.searchsorted(seg_ids, np.arange(M + 1))
        got = fast._plane_fits(pts, seg_ids, starts, zc, M)
        want = ref._plane_fits(pts, seg_ids, starts, zc, M)
        for x, y in zip(got, want):
            assert np.array_equal(x, y)
        assert M == 1 or (0 < float(want[3].max()) and float(want[3].min()) < 1)
