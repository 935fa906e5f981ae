"""The depth-source protocol: where the depth of a keyframe comes from.

A :class:`DepthSource` turns a keyframe (colour, pose, intrinsics, optional sensor depth) into a
:class:`DepthEstimate`: metric depth at the frame's resolution (0 = no depth) and an optional
per-pixel confidence in [0, 1] that scales the Gaussian confidence omega. Sources with per-map state
(the stereo reference views) get their own instance per map.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import FrameError


@dataclass
class DepthEstimate:
    """Depth of one keyframe as the mapper uses it.

    Attributes:
        depth: [H, W] float32 metres, 0 where there is no (confident) depth.
        confidence: [H, W] float32 in [0, 1], or None (every valid pixel counts fully: the sensor).
        reference_only: the frame could not be given depth (a stereo source without a usable
            reference view yet); the mapper keeps it as a reference and adds no Gaussians.
        note: why, for the frame report ("" when nothing to say).
        stats: small numbers for the report / benchmarks (e.g. ``references``, ``filled``).
    """

    depth: torch.Tensor
    confidence: torch.Tensor | None = None
    reference_only: bool = False
    note: str = ""
    stats: dict | None = None


class DepthSource:
    """Base class of depth sources.

    Subclasses set ``name`` and ``needs_depth`` (the frame must carry depth) and implement
    :meth:`estimate`; stereo sources also :meth:`observe` each applied keyframe.
    """

    name = "base"
    needs_depth = True
    uses_references = False

    def estimate(self, frame, depth_range: tuple[float, float] | None = None) -> DepthEstimate:
        """Depth of ``frame`` (an :class:`~embodiedsplat.Frame`). ``depth_range``: (near, far) metres
        the scene is expected in (from the map), or None. Must not change the source's state."""
        raise NotImplementedError

    def observe(self, frame, estimate: DepthEstimate | None) -> None:
        """``frame`` became a keyframe of the map (called after the map changed, never on error)."""

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass

    def require_depth(self, frame) -> torch.Tensor:
        if frame.depth is None:
            raise FrameError("depth", f"missing: the map's depth_source is {self.name!r}, which needs a depth "
                             "image (use depth_source 'mvs' for colour-only frames)")
        return frame.depth
