"""A labelled synthetic indoor benchmark: procedural rooms, a ray-cast RGB-D sensor, simulated perception.

``generate_scene(dir, SceneSpec(seed=...))`` writes a scene in the ScanNet export layout (with
``label-filt/``, ``instance-filt/``, ``classes.txt`` and the labels PLY) that
:class:`~embodiedsplat.datasets.ScanNetDataset` reads; :class:`SimulatedPerception` turns its label
images into instance masks and text-encoder features with controllable faults.
"""

from .generate import GeneratedScene, SceneSpec, generate_scene
from .scene import CLASSES, ROOM_TYPES, Scene, make_scene
from .sensor import SensorNoise

try:  # make create_perception("simulated", scene_dir=...) available once this package is imported
    from .perception import register as _register

    _register()
except ImportError:  # pragma: no cover - perception package absent
    pass

__all__ = [
    "CLASSES", "GeneratedScene", "ROOM_TYPES", "Scene", "SceneSpec", "SensorNoise", "generate_scene", "make_scene",
]
