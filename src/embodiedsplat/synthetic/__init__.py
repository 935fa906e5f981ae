"""A labelled synthetic indoor benchmark: procedural rooms, a ray-cast RGB-D sensor, simulated perception.

``generate_scene(dir, SceneSpec(seed=...))`` writes a scene in the ScanNet export layout (with
``label-filt/``, ``instance-filt/``, ``classes.txt`` and the labels PLY) that
:class:`~embodiedsplat.datasets.ScanNetDataset` reads; :class:`SimulatedPerception` turns its label
images into instance masks and text-encoder features with controllable faults.
"""

from .generate import GeneratedScene, SceneSpec, generate_scene
from .scene import CLASSES, ROOM_TYPES, Scene, make_scene
from .sensor import SensorNoise

from .perception import register as _register

_register()   # create_perception("simulated", scene_dir=...) works once this package is imported

__all__ = [
    "CLASSES", "GeneratedScene", "ROOM_TYPES", "Scene", "SceneSpec", "SensorNoise", "generate_scene", "make_scene",
]
