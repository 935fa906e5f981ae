"""``sensor`` and ``supplied``: the depth the frame carries (supp. A.1 "Using Ground-Truth Depth Maps")."""

from __future__ import annotations

from .base import DepthEstimate, DepthSource


class SensorDepth(DepthSource):
    """The frame's depth as measured (the RGB-D setting); no per-pixel confidence."""

    name = "sensor"

    def estimate(self, frame, depth_range=None) -> DepthEstimate:
        return DepthEstimate(self.require_depth(frame))


class SuppliedDepth(DepthSource):
    """Depth computed by the sender (e.g. a learned estimator run on the agent), with its optional
    per-pixel confidence (``Frame.depth_confidence``, [H, W] in [0, 1]); pixels of confidence 0 are holes."""

    name = "supplied"

    def estimate(self, frame, depth_range=None) -> DepthEstimate:
        depth = self.require_depth(frame)
        conf = frame.depth_confidence
        if conf is not None:
            depth = depth.masked_fill(conf <= 0, 0.0)
        return DepthEstimate(depth, conf)
