"""An explicit, reproducible mapping from ImageNet-1k class names to common indoor words.

ImageNet names the fine kind ("dining table", "rocking chair", "coffee mug"); people ask for the
common word ("table", "chair", "mug"). WordNet's hypernyms would give this mapping, but no WordNet
data can be had offline here (nltk downloads its corpus at run time), so it is derived from the
class-name strings by one rule plus a short list of exceptions, written down below and not fitted to
any scene:

1. the *head noun* of a clean class name is its last word, after dropping a parenthesised note and
   any alternative after " / " ("entertainment center (furniture)" -> "center",
   "shoji screen / room divider" -> "screen");
2. a class maps to ``HEAD_NOUNS[head]`` when the head noun is listed there;
3. ``EXTRA`` maps whole names the rule cannot see (a head noun that is a synonym: "desk",
   "washbasin" ...) and ``EXCLUDE`` removes names where the head noun means something else
   ("Dutch oven" is a pot).

:func:`indoor_words` is a pure function of the class-name list: the same list gives the same mapping.
"""

from __future__ import annotations

__all__ = ["HEAD_NOUNS", "EXTRA", "EXCLUDE", "head_noun", "indoor_word", "indoor_words"]

HEAD_NOUNS: dict[str, str] = {
    "table": "table",
    "desk": "table",
    "chair": "chair",
    "throne": "chair",
    "couch": "sofa",
    "bed": "bed",
    "sink": "sink",
    "washbasin": "sink",
    "monitor": "television",
    "television": "television",
    "mug": "mug",
    "cup": "mug",
    "bottle": "bottle",
    "cabinet": "cupboard",
    "wardrobe": "cupboard",
    "chiffonier": "cupboard",
    "bookcase": "shelf",
    "lamp": "lamp",
    "lampshade": "lamp",
    "computer": "computer",
    "keyboard": "keyboard",
    "clock": "clock",
    "bowl": "bowl",
    "plate": "plate",
    "pillow": "pillow",
    "refrigerator": "refrigerator",
    "oven": "oven",
    "stove": "oven",
    "dishwasher": "dishwasher",
    "door": "door",
    "book": "book",
    "jug": "jug",
    "vase": "vase",
    "curtain": "curtain",
}
"""Head noun -> indoor word."""

EXTRA: dict[str, str] = {
    "plant pot": "plant",
    "toilet seat": "toilet",
    "window shade": "window",
    "window screen": "window",
    "sliding door": "door",
    "entertainment center (furniture)": "cupboard",
    "storage chest": "cupboard",
}
"""Whole clean name -> indoor word (applied before the head-noun rule)."""

EXCLUDE: frozenset[str] = frozenset({"Dutch oven", "hot pot", "measuring cup", "keyboard space bar"})
"""Names the head-noun rule would map wrongly."""


def head_noun(name: str) -> str:
    """The last word of a clean class name, without a parenthesised note or an " / " alternative."""
    base = name.split(" / ")[0].split("(")[0].strip()
    return base.split()[-1] if base else ""


def indoor_word(name: str) -> str | None:
    """The common indoor word of one ImageNet clean class name, or None."""
    if name in EXCLUDE:
        return None
    if name in EXTRA:
        return EXTRA[name]
    return HEAD_NOUNS.get(head_noun(name))


def indoor_words(class_names: list[str]) -> dict[int, str]:
    """Class index -> indoor word, for the classes that have one."""
    return {i: w for i, n in enumerate(class_names) if (w := indoor_word(n)) is not None}
