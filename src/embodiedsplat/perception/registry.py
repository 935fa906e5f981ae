"""Backends by name: ``create_perception("conse-dense")``; other modules add theirs with
:func:`register_backend`.

The registry is the one piece of module state in the package: a name -> factory table that is
filled at import time with the built-in backends (their heavy imports happen only when a
factory runs) and extended by explicit ``register_backend`` calls. The registry imports no
backend outside this package: ``"simulated"`` is registered by :mod:`embodiedsplat.synthetic`
when that package is imported.
"""

from __future__ import annotations

import inspect
import threading
from collections.abc import Callable
from pathlib import Path

from ..errors import ConfigError
from .base import Perception, Segmenter

__all__ = ["available_backends", "create_perception", "register_backend", "make_segmenter"]

_FACTORIES: dict[str, Callable[..., Perception]] = {}
_LOCK = threading.Lock()


def register_backend(name: str, factory: Callable[..., Perception], *, replace: bool = False) -> None:
    """Make ``create_perception(name, device, **options)`` call ``factory(device=device, **options)``.

    Raises:
        ConfigError: empty name, non-callable factory, or a name already taken (unless ``replace``).
    """
    if not isinstance(name, str) or not name.strip():
        raise ConfigError("perception.backend", f"got name {name!r}, expected a non-empty string")
    if not callable(factory):
        raise ConfigError("perception.backend", f"factory for {name!r} is {type(factory).__name__}, not callable")
    with _LOCK:
        if name in _FACTORIES and not replace and _FACTORIES[name] is not factory:
            raise ConfigError("perception.backend", f"{name!r} is already registered (pass replace=True)")
        _FACTORIES[name] = factory


def available_backends() -> list[str]:
    """Registered backend names, sorted."""
    with _LOCK:
        return sorted(_FACTORIES)


def create_perception(name: str, device: str = "cpu", threads: int | None = None, **options) -> Perception:
    """Build the named backend. ``threads``: the torch thread count its ``process`` keeps
    (:attr:`Perception.threads`; None: torch's count is left alone).

    Raises:
        ConfigError: unknown name (the message lists the available ones), an option the backend
            does not take, or a backend's own configuration error (e.g. a missing model path,
            named in the message).
    """
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ConfigError("threads", f"got {threads!r}, expected a positive int or None")
    with _LOCK:
        factory = _FACTORIES.get(name)
    if factory is None:
        raise ConfigError(
            "perception.backend", f"unknown backend {name!r}; available: {', '.join(available_backends())}"
        )
    try:
        inspect.signature(factory).bind(device=device, **options)
    except TypeError as e:
        raise ConfigError("perception.options", f"backend {name!r}: {e}") from e
    except ValueError:  # builtins without a signature: let the call decide
        pass
    perception = factory(device=device, **options)
    if not isinstance(perception, Perception):
        raise ConfigError(
            "perception.backend", f"factory of {name!r} returned {type(perception).__name__}, expected Perception"
        )
    perception.threads = threads
    return perception


def make_segmenter(segmenter="geometric", options: dict | None = None) -> Segmenter:
    """A segmenter from a name (``"geometric"``, ``"color"``) or an object with ``segment``."""
    options = dict(options or {})
    if not isinstance(segmenter, str):
        if not isinstance(segmenter, Segmenter):
            raise ConfigError("segmenter", f"got {type(segmenter).__name__}, expected a name or a Segmenter")
        if options:
            raise ConfigError("segmenter_options", "given together with a segmenter object; configure the object")
        return segmenter
    from .segmentation import ColorSegmenter, GeometricSegmenter

    classes = {"geometric": GeometricSegmenter, "color": ColorSegmenter}
    if segmenter not in classes:
        raise ConfigError("segmenter", f"got {segmenter!r}, expected one of {sorted(classes)}")
    try:
        return classes[segmenter](**options)
    except TypeError as e:
        raise ConfigError("segmenter_options", f"{segmenter!r}: {e}") from e


def _check_options(backend: str, cls, options: dict, skip: tuple[str, ...]) -> None:
    """Unknown options fail before any model is loaded (the message lists the accepted ones)."""
    params = inspect.signature(cls).parameters
    accepted = [p for p in params if p not in skip and p != "self"]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ConfigError(
            "perception.options", f"backend {backend!r} does not take {unknown}; its extractor options are {accepted}"
        )


# --- built-in backends --------------------------------------------------------------------------


def _conse(mode: str, **defaults):
    def factory(
        device: str = "cpu",
        segmenter="geometric",
        segmenter_options: dict | None = None,
        text_model_path=None,
        prompt_template: str = "{}",
        space: str | None = None,
        **extractor_options,
    ) -> Perception:
        from .conse import SPACE, CentredTextEncoder, ConSEExtractor
        from .text import MiniLMTextEncoder

        _check_options(f"conse-{mode}", ConSEExtractor, extractor_options, skip=("text_encoder", "mode", "device"))
        options = {**defaults, **extractor_options}
        seg = make_segmenter(segmenter, segmenter_options)
        weights = options.get("weights_path")
        if weights is not None and not Path(weights).is_file():  # fail before loading the text model
            raise ConfigError("weights_path", f"{str(weights)!r} is not a file (expected an EfficientNet-Lite0 .pth)")
        text = MiniLMTextEncoder(text_model_path, device=device, prompt_template=prompt_template)
        ext = ConSEExtractor(text, mode=mode, device=device, **options)
        default_space = SPACE if text_model_path is None else f"conse-effnetlite0-{text.path.name}"
        # the corrections change the space (a map and its queries must agree on them)
        default_space += "".join(s for s, on in (("-indoor", ext.indoor), ("-centred", ext.centre_vector is not None)) if on)
        if ext.centre_vector is not None:
            text = CentredTextEncoder(text, ext.centre_vector)
        return Perception(seg, ext, text, space=space or default_space)

    factory.__name__ = f"conse_{mode}"
    return factory


def _clip(family: str):
    def factory(
        device: str = "cpu",
        model_path=None,
        mode: str = "crops",
        segmenter="geometric",
        segmenter_options: dict | None = None,
        prompt_template: str = "a photo of a {}.",
        space: str | None = None,
        **options,
    ) -> Perception:
        from .clip import CLIPFamilyExtractor, load_clip_family

        _check_options(family, CLIPFamilyExtractor, options, skip=("model", "family", "mean", "std", "mode", "device",
                                                                    "space"))
        seg = make_segmenter(segmenter, segmenter_options)
        ext, text = load_clip_family(family, model_path, device=device, mode=mode, prompt_template=prompt_template,
                                     **options)
        return Perception(seg, ext, text, space=space or ext.space)

    factory.__name__ = family
    return factory


def _supplied(device: str = "cpu", dim: int | None = None, space: str = "supplied", require_all_used: bool = False):
    from .supplied import SuppliedPerception

    return SuppliedPerception(dim, space=space, require_all_used=require_all_used)


register_backend("conse", _conse("segments", structure=True, indoor_words=True, centre=True))
register_backend("conse-dense", _conse("dense"))
register_backend("conse-crops", _conse("crops"))
register_backend("clip", _clip("clip"))
register_backend("siglip", _clip("siglip"))
register_backend("supplied", _supplied)

