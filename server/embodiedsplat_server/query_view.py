"""An immutable copy of what a query reads of a session's map, published by the session's writer.

A query of a sparse CPU map reads four arrays: the Gaussians' centres, their cache ids and weights, and
the codebook. Under the session lock a query would wait for the keyframe being fused (and, with the
server's perception, for the perception of that keyframe), and a stream of queries would in turn hold
back the writer. Instead the session copies those arrays once per map revision into a :class:`MapView`
(the writer, right after a keyframe, while the map is still; the codebook is shared, see
:func:`make_view`), and queries search the copy without any
lock: they see the map as of the last finished keyframe, and never wait for the next one.

The view is made only for sessions that are being queried (the first query makes it; a session with no
query for ``IDLE_S`` drops it) and only where the search reads nothing else: a sparse CPU map with
semantics. Elsewhere (dense mode, a GPU map, the full variant's 3D features, a map without semantics)
queries search the live map under the session lock, as before.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

IDLE_S = 30.0
"""A session not queried for this long drops its view (memory) and the writer stops refreshing it."""


@dataclass(frozen=True)
class MapView:
    """What :func:`embodiedsplat.search.search` reads of a sparse map, copied at one map revision.

    Quacks like the engine's ``GaussianView`` for the search (``means``, ``sem_idx``, ``sem_w``,
    ``codebook``, ``features`` None). Never written after it is made.
    """

    revision: int
    means: torch.Tensor      # [M, 3] float32 Gaussian centres
    sem_idx: torch.Tensor    # [M, S] int32 / int16 codebook ids of the cache slots
    sem_w: torch.Tensor      # [M, S] float32 / float16 / uint8 slot weights (dead slots 0)
    codebook: torch.Tensor   # [K, D] float32 / float16 entries
    created: float = field(default_factory=time.monotonic)   # when this revision was copied
    features = None          # a sparse map: no per-Gaussian features

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes the view holds of its own (the codebook it shares with the map is not counted)."""
        return sum(t.numel() * t.element_size() for t in (self.means, self.sem_idx, self.sem_w))


def viewable(mapper) -> bool:
    """Whether queries of ``mapper`` can search a :class:`MapView` (a sparse CPU map with semantics)."""
    config = getattr(mapper, "config", None)
    if config is None or getattr(config, "semantic_mode", "sparse") == "dense" or not hasattr(mapper, "gaussians"):
        return False
    if getattr(mapper, "feature_dim", None) is None or len(mapper) == 0:
        return False
    return torch.device(getattr(config, "device", "cpu")).type == "cpu"


def make_view(mapper) -> MapView:
    """Copy the query arrays of ``mapper`` (the caller holds the map still: the session lock).

    The codebook is not copied: ``g.codebook`` is the first K rows of the engine's codebook, whose rows are
    written once when appended and never again (growth moves them to a new tensor, a load replaces it), so
    the K rows this view names stay as they are (tests/service/test_query_view.py checks it).
    """
    g = mapper.gaussians()
    return MapView(int(mapper.revision), g.means.clone(), g.sem_idx.clone(), g.sem_w.clone(), g.codebook)
