"""Depth sources by name: ``create_depth_source("mvs", config)``; :func:`register_depth_source` adds one
(e.g. a learned estimator) behind the same seam.

Like the perception registry, a name -> factory table filled at import time; a factory takes the
map's :class:`~embodiedsplat.MapConfig` and returns a fresh :class:`DepthSource` (one per map: stereo
sources keep reference views).
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from ..errors import ConfigError
from .base import DepthSource
from .completion import CompletedDepth
from .mvs import PlaneSweepStereo
from .sensor import SensorDepth, SuppliedDepth

AUTO = "auto"
"""``MapConfig.depth_source`` default: ``sensor`` for frames with depth, ``mvs`` for frames without."""

_FACTORIES: dict[str, Callable] = {}
_LOCK = threading.Lock()


def stereo_from_config(config, backend: str = "auto") -> PlaneSweepStereo:
    """The map's ``mvs`` source; ``backend``: "auto" (numba kernels on CPU), "numba" or "torch"."""
    return PlaneSweepStereo(width=config.mvs_width, planes=config.mvs_planes, references=config.mvs_references,
                            confidence_min=config.mvs_confidence_min, depth_range=config.mvs_depth_range,
                            device=config.device, backend=backend)


def register_depth_source(name: str, factory: Callable, *, replace: bool = False) -> None:
    """Make ``create_depth_source(name, config)`` call ``factory(config)``."""
    if not isinstance(name, str) or not name.strip() or name == AUTO:
        raise ConfigError("depth_source", f"got name {name!r}, expected a non-empty string other than {AUTO!r}")
    if not callable(factory):
        raise ConfigError("depth_source", f"factory for {name!r} is {type(factory).__name__}, not callable")
    with _LOCK:
        if name in _FACTORIES and not replace and _FACTORIES[name] is not factory:
            raise ConfigError("depth_source", f"{name!r} is already registered (pass replace=True)")
        _FACTORIES[name] = factory


def available_depth_sources() -> list[str]:
    """Registered names, sorted (``auto`` is not a source: it picks ``sensor`` or ``mvs`` per frame)."""
    with _LOCK:
        return sorted(_FACTORIES)


def create_depth_source(name: str, config) -> DepthSource:
    with _LOCK:
        factory = _FACTORIES.get(name)
    if factory is None:
        raise ConfigError("depth_source", f"unknown depth source {name!r}; available: "
                          f"{', '.join([AUTO, *available_depth_sources()])}")
    source = factory(config)
    if not isinstance(source, DepthSource):
        raise ConfigError("depth_source", f"factory of {name!r} returned {type(source).__name__}, expected DepthSource")
    return source


register_depth_source("sensor", lambda config: SensorDepth())
register_depth_source("supplied", lambda config: SuppliedDepth())
register_depth_source("mvs", stereo_from_config)
register_depth_source("completion", lambda config: CompletedDepth(stereo_from_config(config), config.depth_min,
                                                                  config.depth_max))
