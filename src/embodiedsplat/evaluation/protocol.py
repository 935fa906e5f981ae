"""The paper's 3D semantic segmentation protocol: classify Gaussians, annotate GT points, score."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..datasets.labels import LabelledPointCloud
from ..errors import FrameError
from .annotate import annotate_labels, annotate_points
from .classes import DEFAULT_TEMPLATE, prompts
from .metrics import SegmentationScores, confusion_matrix, segmentation_scores


COVERAGE_WARNING = 0.9
"""Below this fraction of GT points observed by some frame, the result carries a warning."""


@dataclass
class EvalResult:
    """Scores on all evaluated GT points and, when an observed mask was given, on the observed ones.

    Attributes:
        scores: all evaluated GT points (unobserved ones count as wrong where no Gaussian reaches).
        observed_scores: the GT points some frame observes (None without ``observed``).
        coverage_observed: fraction of evaluated GT points that some frame observes (None without).
        warnings: human-readable warnings (e.g. low observed coverage); never printed here.
    """

    scores: SegmentationScores
    timings_ms: dict = field(default_factory=dict)
    num_points: int = 0
    observed_scores: SegmentationScores | None = None
    coverage_observed: float | None = None
    warnings: list = field(default_factory=list)

    def to_dict(self) -> dict:
        out = {**self.scores.to_dict(), "timings_ms": self.timings_ms, "num_points": self.num_points,
               "warnings": list(self.warnings)}
        if self.observed_scores is not None:
            out.update(miou_observed=self.observed_scores.miou, macc_observed=self.observed_scores.macc,
                       coverage_observed=self.coverage_observed)
        return out


def gt_indices(labels: np.ndarray, class_ids: list[int]) -> np.ndarray:
    """[N] GT class ids -> [N] index into ``class_ids`` (-1 = not evaluated / unlabelled)."""
    lut = np.full(max(max(class_ids), int(labels.max(initial=0))) + 1, -1, np.int64)
    lut[np.asarray(class_ids)] = np.arange(len(class_ids))
    return np.where(labels >= 0, lut[np.clip(labels, 0, None)], -1)


def evaluate_map(
    mapper, gt: LabelledPointCloud, class_ids: list[int], class_names: list[str], encode_text,
    template: str = DEFAULT_TEMPLATE, cutoff: float = 3.0, class_embeddings: torch.Tensor | None = None,
    observed: np.ndarray | None = None, features: str = "2d", tau: float | None = None,
) -> EvalResult:
    """mIoU / mACC of ``mapper``'s Gaussians on the labelled points ``gt``.

    Args:
        mapper: an :class:`~embodiedsplat.OnlineMapper` (``classify`` + ``gaussians``).
        gt: labelled points; only those whose label is in ``class_ids`` are scored.
        class_ids, class_names: the candidate classes (the order defines the prediction index).
        encode_text: ``list[str] -> [C, D]`` unit embeddings (the perception's ``encode_text``).
        template: prompt template of the class names.
        cutoff: Mahalanobis support in standard deviations.
        class_embeddings: optional precomputed [C, D] prompt embeddings (skips ``encode_text``).
        observed: optional [N] bool over ``gt``'s points: observed by some frame
            (:class:`~embodiedsplat.evaluation.observed.ObservedPoints`); adds the scores on those
            points and their coverage, and a warning when it is below :data:`COVERAGE_WARNING`.
        features: what classifies the Gaussians: "2d", or on a full-variant map "3d" / "ensemble".
        tau: the ensemble's exponent (None: the map's ``ensemble_tau``).
    """
    if len(class_ids) != len(class_names) or not class_ids:
        raise FrameError("classes", f"got {len(class_ids)} ids and {len(class_names)} names, expected equal > 0")
    t0 = time.perf_counter()
    emb = class_embeddings if class_embeddings is not None else encode_text(prompts(class_names, template))
    t1 = time.perf_counter()
    g = mapper.gaussians()
    kw = {} if features == "2d" else {"features": features, "tau": tau}  # plain mappers (fakes) take no features=
    probs = mapper.classify(emb.to(g.means.device), return_probs=True, **kw)  # [M, C]
    if probs.is_cuda:
        torch.cuda.synchronize()
    t2 = time.perf_counter()
    target = gt_indices(gt.labels, class_ids)
    sel = target >= 0
    pts = torch.from_numpy(gt.points[sel]).to(g.means.device)
    logits, weight = annotate_points(pts, g.means, g.quats, g.scales, g.opacities, probs, cutoff=cutoff)
    pred = annotate_labels(logits, weight).cpu().numpy()
    t3 = time.perf_counter()
    cm = confusion_matrix(pred, target[sel], len(class_ids))
    scores = segmentation_scores(cm, class_names)
    result = EvalResult(
        scores,
        {"encode_text": 1e3 * (t1 - t0), "classify": 1e3 * (t2 - t1), "annotate": 1e3 * (t3 - t2)},
        int(sel.sum()),
    )
    if observed is not None:
        obs = np.asarray(observed, bool).reshape(-1)
        if obs.shape[0] != len(gt.labels):
            raise FrameError("observed", f"got {obs.shape[0]} flags for {len(gt.labels)} GT points")
        seen = obs[sel]
        result.coverage_observed = float(seen.mean()) if seen.size else 0.0
        result.observed_scores = segmentation_scores(
            confusion_matrix(pred[seen], target[sel][seen], len(class_ids)), class_names)
        if result.coverage_observed < COVERAGE_WARNING:
            result.warnings.append(
                f"only {100 * result.coverage_observed:.1f}% of the evaluated GT points are observed by some frame "
                f"(< {100 * COVERAGE_WARNING:.0f}%): mIoU on all points mixes in unexplored GT; see miou_observed")
    return result
