"""The heatmap's default colour range: percentiles of the covered pixels, so a view whose scores sit
in a narrow band with a few outliers still spreads over the colour map; explicit ranges win."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from embodiedsplat_server.render_api import RenderRequest, encode, heatmap_range, turbo

H, W = 60, 80


def view(scores: np.ndarray, covered: np.ndarray) -> SimpleNamespace:
    """A RenderOutput-like view: ``scores`` [H, W] in the top-1 value channel, alpha 1 where covered."""
    ids = np.where(covered, 0, -1)[..., None].repeat(5, -1)
    return SimpleNamespace(alpha=torch.from_numpy(covered.astype(np.float32)),
                           values=torch.from_numpy(scores.astype(np.float32))[..., None],
                           topk_ids=torch.from_numpy(ids.astype(np.int64)))


def request(**kw) -> RenderRequest:
    return RenderRequest(pose=np.eye(4).tolist(), intrinsics={"fx": 50, "fy": 50, "cx": 40, "cy": 30},
                         width=W, height=H, mode="heatmap", embedding=[1.0, 0.0], **kw)


@pytest.fixture
def narrow_band():
    """The README's case: most covered pixels in 0.16-0.36, a few outliers at 0 and 0.95, half uncovered."""
    rng = np.random.default_rng(3)
    scores = rng.uniform(0.16, 0.36, (H, W))
    covered = np.zeros((H, W), bool)
    covered[:, W // 2:] = True
    out = np.argwhere(covered)[rng.choice(covered.sum(), 20, replace=False)]
    scores[out[:10, 0], out[:10, 1]] = 0.0
    scores[out[10:, 0], out[10:, 1]] = 0.95
    return scores, covered


def test_default_range_is_the_2nd_to_98th_percentile_of_covered_pixels(narrow_band):
    scores, covered = narrow_band
    raw, img, headers = encode(request(), view(scores, covered))
    lo, hi = float(headers["X-Score-Min"]), float(headers["X-Score-Max"])
    p2, p98 = np.percentile(scores[covered].astype(np.float32), [2, 98])
    assert (lo, hi) == (pytest.approx(p2, rel=1e-5), pytest.approx(p98, rel=1e-5))
    assert 0.16 <= lo < 0.2 and 0.32 < hi <= 0.36          # not min..max (0 .. 0.95)
    assert headers["X-Score-Range"] == "percentiles-2-98"
    # the band now spans the colour map: its darkest and brightest ends both appear
    band = img[covered]
    assert (np.abs(band.astype(int) - turbo(np.array(0.0)).astype(int)).sum(-1) == 0).mean() > 0.01
    assert (np.abs(band.astype(int) - turbo(np.array(1.0)).astype(int)).sum(-1) == 0).mean() > 0.01
    assert len(np.unique(band.reshape(-1, 3), axis=0)) > 100
    assert (img[~covered] == 0).all() and np.isnan(raw[~covered]).all()
    # with min..max the same view is a flat band of few colours (what the README example showed)
    flat = turbo((scores[covered] - 0.0) / 0.95)
    assert len(np.unique(flat, axis=0)) < len(np.unique(band.reshape(-1, 3), axis=0))


def test_an_explicit_range_is_honoured(narrow_band):
    scores, covered = narrow_band
    _, img, headers = encode(request(score_range=(0.0, 1.0)), view(scores, covered))
    assert (headers["X-Score-Min"], headers["X-Score-Max"], headers["X-Score-Range"]) == ("0", "1", "request")
    np.testing.assert_array_equal(img[covered], turbo(scores[covered].astype(np.float32)))


def test_degenerate_views():
    assert heatmap_range(np.empty(0, np.float32)) == ((0.0, 1.0), "none")
    const = np.full(100, 0.25, np.float32)
    assert heatmap_range(const) == ((0.25, 0.25), "min-max")
    # all but two pixels at one value: the percentiles coincide, the range widens to min..max
    few = np.concatenate([np.full(300, 0.25), [0.1, 0.9]]).astype(np.float32)
    (lo, hi), source = heatmap_range(few)
    assert source == "min-max" and (lo, hi) == (pytest.approx(0.1), pytest.approx(0.9))
    assert heatmap_range(few, (0.2, 0.3)) == ((0.2, 0.3), "request")
    _, img, headers = encode(request(), view(np.full((H, W), 0.4), np.ones((H, W), bool)))
    assert headers["X-Score-Range"] == "min-max" and np.isfinite(img).all()
