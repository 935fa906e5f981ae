"""What the service needs of a map (:class:`Mapper`), and its factories: the engine's OnlineMapper, or a
no-op mapper for ingest-path benchmarks."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import torch

from .errors import ServiceError

if TYPE_CHECKING:
    from embodiedsplat import Frame
    from embodiedsplat.mapper import GaussianView

log = logging.getLogger("embodiedsplat.server")


@runtime_checkable
class FrameOutcome(Protocol):
    """What :meth:`Mapper.add_frame` reports (the engine's ``FrameReport`` is one)."""

    keyframe: bool                   # the frame changed the map
    timings_ms: dict[str, float]     # per-stage times (exported as metrics)


@runtime_checkable
class Mapper(Protocol):
    """The map of one session, as the service uses it: the session worker writes (``add_frame``), the REST
    handlers read under the session lock. The engine's :class:`~embodiedsplat.OnlineMapper` and
    :class:`NoopMapper` satisfy it (checked in tests/service/test_mappers.py)."""

    @property
    def revision(self) -> int:
        """Changes whenever the map changes; what is derived from the map is valid for one revision."""

    @property
    def feature_dim(self) -> int | None:
        """Dimension D of the map's semantic features (None before any frame carried perception)."""

    def __len__(self) -> int:
        """Number of Gaussians M."""

    def add_frame(self, frame: Frame) -> FrameOutcome: ...

    def gaussians(self) -> GaussianView:
        """The map's Gaussians (aliasing the map: read under the session lock)."""

    def query(self, text_embeddings: torch.Tensor) -> torch.Tensor:
        """[Q, D] (or [D]) unit embeddings -> per-Gaussian similarity [M, Q] (or [M])."""

    def classify(self, class_embeddings: torch.Tensor, return_probs: bool = False):
        """[C, D] class embeddings -> probs [M, C] if ``return_probs`` else (labels [M] int64, confidence [M])."""

    def top_k(self, embeddings: torch.Tensor, k: int, *, boxes: int = 0, use_index: bool = True):
        """The ``k`` best Gaussians per query embedding [Q, D] (exact; see ``OnlineMapper.top_k``)."""

    def search_cache_bytes(self) -> int:
        """Memory held by what :meth:`top_k` derived from the current map."""

    def stats(self) -> dict: ...

    def state_dict(self) -> dict: ...


class MapperFactory(Protocol):
    """Makes the map of a new session, or of one restored from a snapshot."""

    def __call__(self) -> Mapper: ...

    def from_state(self, state: dict) -> Mapper: ...


MODEL_BACKENDS = ("clip", "siglip")
"""Backends that load their weights from ``--perception-model-path`` (a ``save_pretrained`` directory)."""


def load_perception(name: str, device: str, cache_dir=None, model_path=None):
    """The perception bundle named by ``--perception`` (None for 'supplied' / 'none').

    ConSE backends cache their 1000 class-name embeddings in ``cache_dir`` (when given), which
    saves encoding them again at every start. CLIP / SigLIP load the model saved in ``model_path``
    (``--perception-model-path``); a missing or unreadable directory is a ConfigError naming it,
    raised here, at start.
    """
    from embodiedsplat.errors import ConfigError

    if name in ("", "none", "supplied"):
        if model_path is not None:
            raise ConfigError("perception_model_path", f"given ({str(model_path)!r}) but --perception {name or 'none'} "
                              f"loads no model; it is for {' / '.join(MODEL_BACKENDS)}")
        return None
    from embodiedsplat.perception import create_perception

    options: dict = {}
    if name in MODEL_BACKENDS:
        if model_path is None:
            raise ConfigError("perception_model_path", f"--perception {name} needs --perception-model-path "
                              "(EMBODIEDSPLAT_PERCEPTION_MODEL_PATH): a local directory holding the model saved "
                              "with save_pretrained (config.json, weights, tokenizer files)")
        options["model_path"] = str(model_path)
    elif model_path is not None:
        raise ConfigError("perception_model_path", f"given ({str(model_path)!r}) but --perception {name} takes no "
                          f"model directory; it is for {' / '.join(MODEL_BACKENDS)}")
    if cache_dir is not None and name.startswith("conse"):
        options["cache_dir"] = str(cache_dir)
    log.info("loading perception backend %s on %s%s", name, device,
             f" from {model_path}" if model_path is not None else "")
    try:
        return create_perception(name, device=device, **options)
    except ConfigError as exc:
        if exc.field != "model_path":
            raise
        raise ConfigError("perception_model_path", str(exc).removeprefix("model_path: ")) from exc


class EngineMapperFactory:
    def __init__(self, device: str = "cpu", perception=None, config: dict | None = None):
        from embodiedsplat import MapConfig

        self.config = MapConfig.from_dict({**(config or {}), "device": device})
        self.perception = perception

    def __call__(self, variant: str | None = None) -> Mapper:
        """A new map (``variant``: "fast" / "full" overrides the server's config for this session)."""
        from embodiedsplat import OnlineMapper

        config = self.config if variant is None else self.config.replace(variant=variant)
        return OnlineMapper(config, perception=self.perception)

    def from_state(self, state: dict) -> Mapper:
        from embodiedsplat import OnlineMapper

        return OnlineMapper.from_state_dict(state, device=self.config.device, perception=self.perception)


@dataclass
class _Report:
    keyframe: bool = False
    timings_ms: dict = field(default_factory=dict)


class NoopMapper:
    """Accepts validated frames and keeps nothing (measures decode + validate + queue alone).

    Its map never changes (``revision`` 0, no Gaussians, no features); the map reads (``gaussians``,
    ``query``, ``classify``, ``top_k``) refuse with FAILED_PRECONDITION: there is no map to read.
    """

    revision = 0
    feature_dim = None

    def __init__(self):
        self.frames = 0

    def __len__(self) -> int:
        return 0

    def add_frame(self, frame: Frame) -> _Report:
        self.frames += 1
        return _Report()

    @staticmethod
    def _no_map() -> ServiceError:
        return ServiceError("FAILED_PRECONDITION", 409, "this server keeps no map (--mapper noop)", "mapper")

    def gaussians(self) -> GaussianView:
        raise self._no_map()

    def query(self, text_embeddings: torch.Tensor) -> torch.Tensor:
        raise self._no_map()

    def classify(self, class_embeddings: torch.Tensor, return_probs: bool = False):
        raise self._no_map()

    def top_k(self, embeddings: torch.Tensor, k: int, *, boxes: int = 0, use_index: bool = True):
        raise self._no_map()

    def search_cache_bytes(self) -> int:
        return 0

    def stats(self) -> dict:
        return {"frames_received": self.frames, "num_gaussians": 0, "codebook_size": 0}

    def state_dict(self) -> dict:
        return {"noop_frames": torch.tensor(self.frames)}


class NoopMapperFactory:
    perception = None

    def __call__(self, variant: str | None = None) -> NoopMapper:
        return NoopMapper()

    def from_state(self, state: dict) -> NoopMapper:
        m = NoopMapper()
        m.frames = int(state["noop_frames"])
        return m
