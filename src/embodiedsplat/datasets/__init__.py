"""Dataset readers: each yields validated :class:`~embodiedsplat.Frame` objects."""

from .seven_scenes import SevenScenesDataset, default_data_root

__all__ = ["SevenScenesDataset", "default_data_root"]
