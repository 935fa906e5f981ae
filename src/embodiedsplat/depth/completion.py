"""``completion``: sensor depth whose holes are filled by multi-view stereo.

Sensors leave holes: no return (0 / 65535 raw), flying pixels at depth edges (a mix of the
foreground and the background), glass and dark surfaces (no return again). The holes of the sensor
depth -- invalid pixels, and the band of pixels at a depth discontinuity -- take the ``mvs`` depth
where it is confident; every other pixel keeps the sensor value untouched. The sweep range comes
from the sensor depth itself.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .base import DepthEstimate, DepthSource
from .mvs import PlaneSweepStereo

EDGE_RATIO = 0.1
"""A valid sensor pixel is an edge pixel when a 4-neighbour's depth differs by more than this fraction."""


def sensor_holes(depth: torch.Tensor, depth_min: float, depth_max: float, edge_ratio: float = EDGE_RATIO) -> torch.Tensor:
    """[H, W] bool: pixels of ``depth`` ([H, W] float32 metres) without a trustworthy sensor value --
    outside (depth_min, depth_max) (0 = no return), or on a depth discontinuity."""
    d = depth
    valid = torch.isfinite(d) & (d > depth_min) & (d < depth_max)
    z = torch.where(valid, d, torch.zeros_like(d))
    p = F.pad(z[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    H, W = d.shape
    edge = torch.zeros_like(valid)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        n = p[dy:dy + H, dx:dx + W]
        edge |= (n > 0) & ((n - z).abs() > edge_ratio * z)
    return ~valid | (valid & edge)


class CompletedDepth(DepthSource):
    """Sensor depth with its holes (:func:`sensor_holes`) filled from :class:`PlaneSweepStereo`.

    Confidence: 1 on kept sensor pixels, the stereo confidence on filled ones, 0 on holes left.
    """

    name = "completion"
    needs_depth = True
    uses_references = True

    def __init__(self, stereo: PlaneSweepStereo, depth_min: float = 1e-3, depth_max: float = 10.0):
        self.stereo = stereo
        self.depth_min, self.depth_max = float(depth_min), float(depth_max)

    def estimate(self, frame, depth_range=None) -> DepthEstimate:
        sensor = self.require_depth(frame)
        holes = sensor_holes(sensor, self.depth_min, self.depth_max)
        good = ~holes
        conf = good.float()
        depth = torch.where(good, sensor, torch.zeros_like(sensor))
        n_holes = int(holes.sum())
        stats = {"holes": n_holes, "filled": 0, "references": 0}
        if n_holes == 0:
            return DepthEstimate(depth, conf, stats=stats)
        if int(good.sum()) >= 64:  # the sweep range from the sensor, with a margin
            q = torch.quantile(sensor[good][:: max(1, int(good.sum()) // 20000)], torch.tensor([0.01, 0.99]))
            depth_range = (max(float(q[0]) * 0.7, self.stereo.depth_range[0] * 0.5), float(q[1]) * 1.4)
        mvs = self.stereo.estimate(frame, depth_range)
        if mvs.reference_only:
            return DepthEstimate(depth, conf, note="completion: no stereo reference yet, sensor holes stay holes",
                                 stats=stats)
        fill = holes & (mvs.depth > 0)
        stats |= {"filled": int(fill.sum()), "references": mvs.stats.get("references", 0)}
        depth = torch.where(fill, mvs.depth, depth)
        conf = torch.where(fill, mvs.confidence, conf)
        return DepthEstimate(depth, conf, stats=stats)

    def observe(self, frame, estimate=None) -> None:
        self.stereo.observe(frame, estimate)

    def state_dict(self) -> dict:
        return self.stereo.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.stereo.load_state_dict(state)
