"""2D perception behind one seam: instance masks + instance features + a text encoder.

Backends are chosen by name (see :func:`available_backends`); see ``docs/perception.md``::

    from embodiedsplat.perception import create_perception
    perception = create_perception("conse-dense", device="cpu")
    frame = perception.process(frame)              # frame.instance_ids [H, W], instance_features [M, D]
    text = perception.encode_text(["coffee mug"])  # [1, D], same space (perception.space)

Heavy model libraries are imported only when a backend is created.
"""

from .base import (
    ImageFeatureExtractor,
    Perception,
    Segmenter,
    TextEncoder,
    TextEncodingUnavailable,
)
from .registry import available_backends, create_perception, make_segmenter, register_backend
from .segmentation import ColorSegmenter, GeometricSegmenter

__all__ = [
    "Segmenter",
    "ImageFeatureExtractor",
    "TextEncoder",
    "Perception",
    "TextEncodingUnavailable",
    "available_backends",
    "create_perception",
    "register_backend",
    "make_segmenter",
    "GeometricSegmenter",
    "ColorSegmenter",
]
