"""Depth sources: where a keyframe's depth comes from (``MapConfig.depth_source``).

| name | depth | needs a depth image |
| --- | --- | --- |
| ``sensor`` | the frame's depth as measured (RGB-D) | yes |
| ``mvs`` | plane-sweep stereo against recent keyframes (:mod:`.mvs`) | no |
| ``completion`` | sensor depth, holes filled by ``mvs`` (:mod:`.completion`) | yes |
| ``supplied`` | the frame's depth computed by the sender, with ``Frame.depth_confidence`` | yes |

``auto`` (the default) uses ``sensor`` for frames that carry depth and ``mvs`` for those that do not.
"""

from .base import DepthEstimate, DepthSource
from .completion import CompletedDepth, sensor_holes
from .mvs import REFERENCE_ONLY_NOTE, PlaneSweepStereo
from .registry import AUTO, available_depth_sources, create_depth_source, register_depth_source
from .sensor import SensorDepth, SuppliedDepth

__all__ = [
    "AUTO", "CompletedDepth", "DepthEstimate", "DepthSource", "PlaneSweepStereo", "REFERENCE_ONLY_NOTE",
    "SensorDepth", "SuppliedDepth", "available_depth_sources", "create_depth_source", "register_depth_source",
    "sensor_holes",
]
