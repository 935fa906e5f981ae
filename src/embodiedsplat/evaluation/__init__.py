"""Evaluation protocol of the paper (supp. A.1): point annotation by Mahalanobis-weighted Gaussian logits,
mIoU / mACC from one confusion matrix, NYU40 class subsets and prompt templates."""

from .annotate import annotate_labels, annotate_points
from .classes import DEFAULT_TEMPLATE, NYU40, SUBSETS, class_subset, prompts
from .metrics import SegmentationScores, confusion_matrix, segmentation_scores
from .observed import ObservedPoints
from .perception2d import PixelScorer, ScoredPerception
from .protocol import COVERAGE_WARNING, EvalResult, evaluate_map, gt_indices

__all__ = [
    "COVERAGE_WARNING", "ObservedPoints", "PixelScorer", "ScoredPerception",
    "DEFAULT_TEMPLATE", "EvalResult", "NYU40", "SUBSETS", "SegmentationScores", "annotate_labels",
    "annotate_points", "class_subset", "confusion_matrix", "evaluate_map", "gt_indices", "prompts",
    "segmentation_scores",
]
