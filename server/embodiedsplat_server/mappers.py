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

    def state_dict(self) -> dict:
        """The map's state; its tensors are copies (the session serialises it while the map goes on
        changing, so it is copied once, here, under the session lock)."""


@runtime_checkable
class SkipsByPose(Protocol):
    """A :class:`Mapper` whose keyframe test needs only the pose: the session decodes a frame's images
    only when the frame will be a keyframe (the engine's OnlineMapper; NoopMapper unless it decodes all)."""

    def keyframe_due(self, pose: torch.Tensor) -> bool:
        """Whether a frame at this validated [4, 4] float64 pose would be a keyframe now."""

    def skip_frame(self, pose: torch.Tensor) -> FrameOutcome:
        """Count a frame the keyframe test skips, from its pose alone (no images)."""

    def keyframe_predictor(self):
        """A copy of the keyframe test's state (``is_keyframe(pose)``, ``commit(pose, keyframe)``), which
        the session runs ahead over its queue to decode future keyframes in advance."""


class MapperFactory(Protocol):
    """Makes the map of a new session, or of one restored from a snapshot. The session's options are
    keyword arguments, given only when a session sets them (``variant=``, ``gravity=``, ``map_config=``:
    see :class:`EngineMapperFactory`), so a factory that takes none still serves default sessions."""

    def __call__(self, depth_source: str = "") -> Mapper: ...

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

    def __call__(self, depth_source: str = "", variant: str | None = None, gravity: list[float] | None = None,
                 map_config: dict | None = None) -> Mapper:
        """A new map; ``depth_source`` ("" = the configured one) is the session's CreateSession option,
        ``variant`` ("fast" / "full"; None = the configured one), ``gravity`` (a world direction; None = the
        configured one) and ``map_config`` (MapConfig field -> value, validated by the caller:
        ``validation.check_map_config``; None = the configured ones) override the server's config for it."""
        from embodiedsplat import OnlineMapper

        config = self.config.replace(depth_source=depth_source) if depth_source else self.config
        config = config if variant is None else config.replace(variant=variant)
        config = config if gravity is None else config.replace(gravity=tuple(gravity))
        config = config.replace(**map_config) if map_config else config
        return OnlineMapper(config, perception=self.perception)

    def from_state(self, state: dict) -> Mapper:
        from embodiedsplat import OnlineMapper

        return OnlineMapper.from_state_dict(state, device=self.config.device, perception=self.perception)


@dataclass
class _Report:
    keyframe: bool = False
    timings_ms: dict = field(default_factory=dict)


class NoopDecodeAllMapper:
    """Accepts validated frames and keeps nothing, without a keyframe test: every frame is decoded and
    validated (``--mapper noop-decode-all``: decode + validate + queue alone).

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


class NoopMapper(NoopDecodeAllMapper):
    """:class:`NoopDecodeAllMapper` with the engine's keyframe test (default MapConfig), a
    :class:`SkipsByPose`: the session decodes only keyframes (``--mapper noop``: the ingest path without
    the map stages)."""

    def __init__(self):
        from embodiedsplat import MapConfig

        super().__init__()
        self._config = MapConfig()
        self.keyframes = self._new_selector()

    def _new_selector(self):
        from embodiedsplat.keyframes import KeyframeSelector

        return KeyframeSelector(self._config.keyframe_distance, self._config.warmup_frames)

    def add_frame(self, frame: Frame) -> _Report:
        self.frames += 1
        self.keyframes.commit(frame.pose, self.keyframes.is_keyframe(frame.pose))
        return _Report()   # keyframe False: the map did not change

    def keyframe_due(self, pose: torch.Tensor) -> bool:
        return self.keyframes.is_keyframe(pose)

    def skip_frame(self, pose: torch.Tensor) -> _Report:
        if self.keyframe_due(pose):
            raise ServiceError("INTERNAL", 500, "skip_frame on a keyframe")
        self.frames += 1
        self.keyframes.commit(pose, False)
        return _Report()

    def keyframe_predictor(self):
        sel = self._new_selector()
        sel.load_state_dict(dict(self.keyframes.state_dict()))
        return sel


class NoopMapperFactory:
    perception = None

    def __init__(self, decode_all: bool = False):
        self.cls = NoopDecodeAllMapper if decode_all else NoopMapper

    def __call__(self, depth_source: str = "", variant: str | None = None, gravity: list[float] | None = None,
                 map_config: dict | None = None) -> NoopMapper:
        return self.cls()

    def from_state(self, state: dict) -> NoopMapper:
        m = self.cls()
        m.frames = int(state["noop_frames"])
        return m
