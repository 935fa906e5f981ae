"""The mapper with a perception that fills depth holes (the ``conse`` worktop fill's seam): filled
pixels get Gaussians at the perception's lower confidence, are not counted as sensed depth, are no
evidence for floater removal, and a perception may never change a sensed pixel."""

from __future__ import annotations

import pytest
import torch

from embodiedsplat import Frame, Intrinsics, MapConfig, OnlineMapper
from embodiedsplat.errors import FrameError
from embodiedsplat.perception import Perception


class _OneSegment:
    def segment(self, frame):
        return torch.zeros(frame.height, frame.width, dtype=torch.int64)


class _Extractor:
    dim = 4

    def __init__(self, change_sensed=False, fill=True):
        self.change_sensed, self.fill = change_sensed, fill

    def fill_depth(self, frame, ids):
        if not self.fill:
            return frame, ids
        depth = frame.depth.clone()
        hole = depth <= 0
        depth[hole] = 2.0  # the "plane"
        if self.change_sensed:
            depth[0, 0] += 0.5
        conf = torch.where(hole, torch.tensor(0.3), torch.tensor(1.0))
        return frame.with_depth(depth, conf), ids

    def extract(self, frame, ids):
        return torch.eye(4)[:1]


def _frame():
    depth = torch.full((32, 32), 2.0)
    depth[8:16, 8:24] = 0.0  # 128 holes of 1024
    return Frame(torch.full((32, 32, 3), 100, dtype=torch.uint8), depth, Intrinsics(30.0, 30.0, 15.5, 15.5),
                 torch.eye(4, dtype=torch.float64))


@pytest.mark.parametrize("fill", [False, True])
def test_filled_holes_get_gaussians_at_the_fill_confidence_and_are_not_sensed(fill):
    cfg = MapConfig(stride=1)
    mapper = OnlineMapper(cfg, Perception(_OneSegment(), _Extractor(fill=fill), None, "toy"))
    rep = mapper.add_frame(_frame())
    assert rep.depth_coverage == pytest.approx(1 - 128 / 1024)  # sensed depth only
    assert rep.depth_filled == pytest.approx(128 / 1024 if fill else 0.0)
    assert len(mapper) == (1024 if fill else 1024 - 128)
    conf = mapper.gaussians().confidence.reshape(-1)
    if fill:
        sensed_conf = float(conf.max())
        # the filled ones carry the fill's 0.3 on top of the same geometry (one plane, same depth)
        assert int((conf < 0.5 * sensed_conf).sum()) == 128
        # floater removal sees the sensed depth only: the filled cells of the kept view are empty
        view = mapper.views[0].depth
        assert int((view == 0).sum()) == 128 and bool((view[8:16, 8:24] == 0).all())
    else:
        assert bool((mapper.views[0].depth[8:16, 8:24] == 0).all())


def test_a_perception_may_not_change_sensed_depth():
    mapper = OnlineMapper(MapConfig(stride=1), Perception(_OneSegment(), _Extractor(change_sensed=True), None, "toy"))
    with pytest.raises(FrameError, match="sensed depth"):
        mapper.add_frame(_frame())
    assert len(mapper) == 0
