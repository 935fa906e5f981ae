"""Mapper factories: the engine's OnlineMapper, or a no-op mapper for ingest-path benchmarks."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import torch

log = logging.getLogger("embodiedsplat.server")


def load_perception(name: str, device: str, cache_dir=None):
    """The perception bundle named by ``--perception`` (None for 'supplied' / 'none').

    ConSE backends cache their 1000 class-name embeddings in ``cache_dir`` (when given), which
    saves encoding them again at every start.
    """
    if name in ("", "none", "supplied"):
        return None
    from embodiedsplat.perception import create_perception

    log.info("loading perception backend %s on %s", name, device)
    options = {"cache_dir": str(cache_dir)} if cache_dir is not None and name.startswith("conse") else {}
    return create_perception(name, device=device, **options)


class EngineMapperFactory:
    def __init__(self, device: str = "cpu", perception=None, config: dict | None = None):
        from embodiedsplat import MapConfig

        self.config = MapConfig.from_dict({**(config or {}), "device": device})
        self.perception = perception

    def __call__(self):
        from embodiedsplat import OnlineMapper

        return OnlineMapper(self.config, perception=self.perception)

    def from_state(self, state: dict):
        from embodiedsplat import OnlineMapper

        return OnlineMapper.from_state_dict(state, device=self.config.device, perception=self.perception)


@dataclass
class _Report:
    keyframe: bool = False
    timings_ms: dict = field(default_factory=dict)


class NoopMapper:
    """Accepts validated frames and keeps nothing (measures decode + validate + queue alone)."""

    def __init__(self):
        self.frames = 0

    def add_frame(self, frame) -> _Report:
        self.frames += 1
        return _Report()

    def stats(self) -> dict:
        return {"frames_received": self.frames, "num_gaussians": 0, "codebook_size": 0}

    def state_dict(self) -> dict:
        return {"noop_frames": torch.tensor(self.frames)}


class NoopMapperFactory:
    perception = None

    def __call__(self) -> NoopMapper:
        return NoopMapper()

    def from_state(self, state: dict) -> NoopMapper:
        m = NoopMapper()
        m.frames = int(state["noop_frames"])
        return m
