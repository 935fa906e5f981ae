"""Answers of a session's queries at its current map revision: a prompt asked again before the map changes
is answered without scoring the map again.

A web tool asks the same few prompts again and again ("chair", "mug"), often from several clients at once,
while a stream changes the map a few times per second. A query's answer (ranked Gaussians, region boxes)
depends only on the query vector(s), ``top_k``, ``boxes`` and the map revision the search read (the query
view, :mod:`.query_view`: an immutable copy per revision). :class:`AnswerCache` keeps the answers of the
latest revision it was given; an answer of an older revision is never returned, and the first answer of a
newer revision drops them all. A hit therefore returns exactly what a search would return at that instant.

Bounded: at most ``capacity`` answers and :data:`TOTAL_ROWS` ranked rows in all (least recently used
dropped first), each answer of at most :data:`MAX_ROWS` (queries x (``top_k`` + 1)); larger answers are not
kept. Keys are digests (:func:`request_key`), a few dozen bytes each. Thread-safe.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict

import numpy as np

MAX_ROWS = 1024
"""Largest answer kept: queries x (``top_k`` + 1) rows (their region boxes come with them)."""
TOTAL_ROWS = 16_384
"""Rows of all kept answers of a session together (a few MB of answer objects at most)."""


def request_key(emb: np.ndarray, texts: list[str] | None, top_k: int, boxes: int) -> tuple:
    """The cache key of a request: a 128-bit digest of its query vectors ``emb`` [Q, D] float32 (bit for bit)
    and texts (the answers carry them), with ``top_k`` and ``boxes``."""
    h = hashlib.blake2b(np.ascontiguousarray(emb).tobytes(), digest_size=16)
    if texts:
        h.update(b"\x00texts\x00" + "\x00".join(texts).encode("utf-8", "surrogatepass"))
    return h.digest(), int(top_k), int(boxes)


class AnswerCache:
    """``get(revision, key)`` / ``put(revision, key, answer, rows)`` for one session.

    ``key``: what fixes the answer besides the map (:func:`request_key`). ``answer``: kept as given and
    returned to every hit (not to be mutated). ``capacity``: answers kept for the current revision; 0 = off.
    Counters: ``hits``, ``misses``.
    """

    def __init__(self, capacity: int = 256, total_rows: int = TOTAL_ROWS):
        if capacity < 0 or total_rows < 0:
            raise ValueError(f"capacity {capacity} and total_rows {total_rows}: expected >= 0")
        self.capacity, self.total_rows = int(capacity), int(total_rows)
        self._mutex = threading.Lock()
        self._revision: int | None = None
        self._answers: OrderedDict = OrderedDict()   # key -> (answer, rows)
        self._rows = 0
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._answers)

    def get(self, revision: int, key):
        """The answer kept for ``key`` at ``revision``, or None (counted as a miss)."""
        with self._mutex:
            kept = self._answers.get(key) if revision == self._revision else None
            if kept is None:
                self.misses += 1
                return None
            self._answers.move_to_end(key)
            self.hits += 1
            return kept[0]

    def put(self, revision: int, key, answer, rows: int) -> bool:
        """Keep ``answer`` (``rows`` ranked rows) for ``key`` at ``revision``; False when not kept (off, too
        large, or an older revision than the one kept)."""
        if self.capacity == 0 or rows > min(MAX_ROWS, self.total_rows):
            return False
        with self._mutex:
            if self._revision is not None and revision < self._revision:
                return False
            if revision != self._revision:
                self._answers.clear()
                self._revision, self._rows = revision, 0
            old = self._answers.pop(key, None)
            self._rows += rows - (old[1] if old is not None else 0)
            self._answers[key] = (answer, rows)
            while len(self._answers) > self.capacity or self._rows > self.total_rows:
                self._rows -= self._answers.popitem(last=False)[1][1]
            return True

    def stats(self) -> dict:
        return {"answers": len(self._answers), "rows": self._rows, "capacity": self.capacity, "revision": self._revision,
                "hits": self.hits, "misses": self.misses}
