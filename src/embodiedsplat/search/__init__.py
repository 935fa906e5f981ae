"""Top-k search of a map's Gaussians for query embeddings: exact answers, pruned passes.

``OnlineMapper.top_k`` is the entry point most callers want; this package is what it runs on.

=====================  ==========================================================================
module                 job
=====================  ==========================================================================
:mod:`.topk`           :func:`search` (the best ``k`` rows, centres, positive counts, boxes),
                       :class:`SearchCache` (derived data per map revision and the index policy),
                       :func:`score_and_select` (the scoring pass: fused, threaded, pruned on CPU)
:mod:`.select`         ranked selection of score columns (:func:`select_top`, sampled thresholds,
                       :class:`RowSelector`) and its torch reference :func:`select_top_reference`
:mod:`.entry_index`    :class:`EntryIndex`: codebook entry -> the Gaussians holding it (pruning)
:mod:`.boxes`          3D boxes of the best-matching regions (:func:`boxes_of_points`,
                       :func:`region_boxes`, :func:`candidate_count`)
=====================  ==========================================================================

Ranking everywhere: score descending, then Gaussian id ascending. No I/O, no global state; the
functions hold no lock: the caller keeps the map unchanged during a call (the mapper's one writer).
"""

from .boxes import BOX_MAX_POINTS, BOX_MIN_COUNT, BOX_QUANTILE, BOX_VOXEL, boxes_of_points, candidate_count, region_boxes
from .entry_index import EntryIndex
from .select import SAMPLE_ROWS, RowSelector, positive_count, select_top, select_top_reference
from .topk import SearchCache, TopK, score_and_select, search

__all__ = [
    "BOX_MAX_POINTS", "BOX_MIN_COUNT", "BOX_QUANTILE", "BOX_VOXEL", "SAMPLE_ROWS", "EntryIndex", "RowSelector",
    "SearchCache", "TopK", "boxes_of_points", "candidate_count", "positive_count", "region_boxes", "score_and_select",
    "search", "select_top", "select_top_reference",
]
