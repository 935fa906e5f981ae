"""Text embeddings of query prompts: a bounded LRU per text encoder and one encoder call for the misses of
concurrent requests.

A web tool asks for the same few prompts again and again ("chair", "a red mug"): encoding one costs a
transformer forward pass (milliseconds of CPU), looking it up costs microseconds. Misses that arrive
while an encoder call runs wait for the next one, which encodes all of them as one batch (a forward
pass on 16 texts costs far less than 16 passes on one). Answers do not depend on the batch: a text's
embedding is computed from that text alone (checked in tests/service/test_text_cache.py).

A vocabulary known in advance (``--text-vocabulary``, or a session's ``vocabulary`` at creation) is
encoded before its first query: :meth:`TextEmbeddingCache.pin` keeps the server's vocabulary outside the
LRU (never evicted), :meth:`TextEmbeddingCache.prefetch` puts a session's into it.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import torch

from .threads import TorchThreads


@dataclass
class _Slot:
    """A text being encoded: its embedding (or the error of encoding it) once ``ready`` is set."""

    value: torch.Tensor | None = None
    error: BaseException | None = None
    ready: threading.Event = field(default_factory=threading.Event)


class TextEmbeddingCache:
    """``encode(texts) -> [Q, D]`` for one text encoder (``perception.encode_text``), cached and batched.

    Args:
        perception: the encoder's owner: ``encode_text(list[str]) -> [Q, D]`` unit float vectors. The
            cache belongs to this one encoder (a text's embedding differs between models).
        capacity: texts kept (least recently used dropped first); 0 = no caching, batching only.
        max_batch: texts per encoder call at most.

    Thread-safe. Counters: ``hits``, ``misses``, ``encoder_calls``, ``encoded`` (texts through the encoder).
    The encoder runs with the torch thread count of the thread that made the cache (the process's
    ``--torch-threads``): a request thread that ran numba's parallel query kernels has its OpenMP count
    moved to all cores (:mod:`.threads`), which the encoder would otherwise follow.
    """

    def __init__(self, perception, capacity: int = 4096, max_batch: int = 64):
        if capacity < 0 or max_batch < 1:
            raise ValueError(f"capacity {capacity} must be >= 0 and max_batch {max_batch} >= 1")
        self.perception = perception
        self.capacity = int(capacity)
        self.max_batch = int(max_batch)
        self._mutex = threading.Lock()
        self._lru: OrderedDict[str, torch.Tensor] = OrderedDict()   # text -> [D] float32
        self._pinned: dict[str, torch.Tensor] = {}   # text -> [D] float32: the vocabulary (pin), never evicted
        self._threads = TorchThreads()
        self._pending: dict[str, _Slot] = {}     # texts queued or being encoded
        self._queue: list[str] = []              # texts waiting for the next encoder call
        self._busy = False                       # a request thread is running encoder calls
        self.hits = self.misses = self.encoder_calls = self.encoded = 0

    def __len__(self) -> int:
        return len(self._lru)

    def encode(self, texts: list[str]) -> torch.Tensor:
        """[Q, D] float32 embeddings of ``texts`` (validated by the caller), in order."""
        out: list[torch.Tensor | None] = [None] * len(texts)
        waits: list[tuple[int, _Slot]] = []
        with self._mutex:
            for i, text in enumerate(texts):
                hit = self._pinned.get(text)
                if hit is None:
                    hit = self._lru.get(text)
                    if hit is not None:
                        self._lru.move_to_end(text)
                if hit is not None:
                    out[i] = hit
                    self.hits += 1
                    continue
                self.misses += 1
                slot = self._pending.get(text)
                if slot is None:
                    slot = self._pending[text] = _Slot()
                    self._queue.append(text)
                waits.append((i, slot))
            lead = bool(waits) and not self._busy
            if lead:
                self._busy = True
        if lead:
            self._lead()
        for i, slot in waits:
            slot.ready.wait()
            if slot.error is not None:
                raise slot.error
            out[i] = slot.value
        if not out:
            return torch.zeros(0, int(getattr(self.perception, "dim", 0) or 0))
        return torch.stack(out)

    def pin(self, texts: list[str]) -> int:
        """Encode ``texts`` (validated by the caller) now, in batches of ``max_batch``, and keep them outside
        the LRU for the cache's lifetime (a server's vocabulary: its first queries find them encoded).
        Returns the number of texts pinned. Raises the encoder's error of the first text that fails."""
        texts = list(dict.fromkeys(texts))
        for i in range(0, len(texts), self.max_batch):
            batch = texts[i: i + self.max_batch]
            emb = self.encode(batch)
            with self._mutex:
                for text, row in zip(batch, emb, strict=True):
                    self._pinned[text] = row.clone()
                    self._lru.pop(text, None)
        return len(texts)

    def prefetch(self, texts: list[str]) -> None:
        """Encode the texts not cached yet into the LRU (a session's vocabulary); errors only logged."""
        try:
            for i in range(0, len(texts), self.max_batch):
                self.encode(texts[i: i + self.max_batch])
        except Exception:  # noqa: BLE001 - a query of the failing text gets the error
            logging.getLogger("embodiedsplat.server").exception("pre-encoding a vocabulary failed")

    def _lead(self) -> None:
        """Encode queued texts, a batch per call, until none is left (texts queued meanwhile included)."""
        while True:
            with self._mutex:
                batch = self._queue[: self.max_batch]
                del self._queue[: self.max_batch]
                if not batch:
                    self._busy = False
                    return
            results = self._encode_batch(batch)
            with self._mutex:
                for text, res in zip(batch, results, strict=True):
                    slot = self._pending.pop(text)
                    if isinstance(res, BaseException):
                        slot.error = res
                    else:
                        slot.value = res
                        if self.capacity:
                            self._lru[text] = res
                            self._lru.move_to_end(text)
                            while len(self._lru) > self.capacity:
                                self._lru.popitem(last=False)
                    slot.ready.set()

    def _encode_batch(self, batch: list[str]) -> list:
        """Embeddings ([D] float32 each) of ``batch``; a failed batch is retried text by text, so that an
        error reaches only the request whose text caused it."""
        try:
            emb = self._call(batch)
            return [emb[j].clone() for j in range(len(batch))]
        except Exception as exc:  # noqa: BLE001 - retried one by one below
            if len(batch) == 1:
                return [exc]
        results: list = []
        for text in batch:
            try:
                results.append(self._call([text])[0].clone())
            except Exception as exc:  # noqa: BLE001 - handed to the requests of this text
                results.append(exc)
        return results

    def _call(self, texts: list[str]) -> torch.Tensor:
        with self._mutex:
            self.encoder_calls += 1
            self.encoded += len(texts)
        self._threads.restore()   # this request thread's count may have been moved by a numba kernel
        emb = self.perception.encode_text(texts).float().cpu()
        if emb.ndim != 2 or emb.shape[0] != len(texts):
            raise RuntimeError(f"text encoder returned {tuple(emb.shape)} for {len(texts)} texts")
        return emb

    def stats(self) -> dict:
        return {"texts": len(self._lru), "pinned": len(self._pinned), "capacity": self.capacity, "hits": self.hits,
                "misses": self.misses,
                "encoder_calls": self.encoder_calls, "encoded": self.encoded}
