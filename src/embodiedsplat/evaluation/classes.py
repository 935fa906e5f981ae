"""NYU40 class names, the paper's ScanNet class subsets and the prompt template."""

from __future__ import annotations

from ..errors import ConfigError

NYU40: dict[int, str] = {
    1: "wall", 2: "floor", 3: "cabinet", 4: "bed", 5: "chair", 6: "sofa", 7: "table", 8: "door", 9: "window",
    10: "bookshelf", 11: "picture", 12: "counter", 13: "blinds", 14: "desk", 15: "shelves", 16: "curtain",
    17: "dresser", 18: "pillow", 19: "mirror", 20: "floor mat", 21: "clothes", 22: "ceiling", 23: "books",
    24: "refrigerator", 25: "television", 26: "paper", 27: "towel", 28: "shower curtain", 29: "box",
    30: "whiteboard", 31: "person", 32: "night stand", 33: "toilet", 34: "sink", 35: "lamp", 36: "bathtub",
    37: "bag", 38: "otherstructure", 39: "otherfurniture", 40: "otherprop",
}

SUBSETS: dict[int, tuple[int, ...]] = {
    19: (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36),
    15: (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 14, 16, 33, 34),
    10: (1, 2, 4, 5, 6, 7, 8, 9, 10, 33),
}

DEFAULT_TEMPLATE = "a {} in a photo."
"""The official code's prompt template."""


def class_subset(subset: int | str, names: dict[int, str] | None = None) -> tuple[list[int], list[str]]:
    """(ids, names) of a subset: 19 / 15 / 10 (NYU40 ids of the paper) or "all" (every id of ``names``).

    Names come from ``names`` (e.g. the scene's class list) where given, else NYU40.
    """
    if subset == "all":
        if not names:
            raise ConfigError("subset", "'all' needs a class list")
        ids = sorted(k for k in names if k > 0)
    else:
        try:
            ids = list(SUBSETS[int(subset)])
        except (KeyError, ValueError):
            raise ConfigError("subset", f"got {subset!r}, expected one of 19, 15, 10 or 'all'") from None
    lookup = {**NYU40, **(names or {})}
    return ids, [lookup.get(i, f"class {i}") for i in ids]


def prompts(names: list[str], template: str = DEFAULT_TEMPLATE) -> list[str]:
    """Class names through the prompt template (``"{}"`` = the bare name)."""
    if "{}" not in template:
        raise ConfigError("template", f"got {template!r}, expected a template containing '{{}}'")
    return [template.format(n) for n in names]
