"""mIoU / mACC from one confusion matrix (the OpenScene metric); unreached points count as wrong."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import FrameError


def confusion_matrix(pred: np.ndarray, gt: np.ndarray, num_classes: int) -> np.ndarray:
    """[C, C + 1] int64 counts: row = ground-truth class 0..C-1, column = prediction, column C = none.

    Points whose ``gt`` is outside 0..C-1 are ignored; a ``pred`` outside 0..C-1 (e.g. -1, unreached)
    lands in the "none" column, i.e. a false negative of its class and nobody's false positive.
    """
    pred, gt = np.asarray(pred).reshape(-1), np.asarray(gt).reshape(-1)
    if pred.shape != gt.shape:
        raise FrameError("pred", f"got {pred.shape[0]} predictions for {gt.shape[0]} ground-truth points")
    keep = (gt >= 0) & (gt < num_classes)
    p = np.where((pred >= 0) & (pred < num_classes), pred, num_classes)[keep].astype(np.int64)
    g = gt[keep].astype(np.int64)
    return np.bincount(g * (num_classes + 1) + p, minlength=num_classes * (num_classes + 1)).reshape(
        num_classes, num_classes + 1)


@dataclass
class SegmentationScores:
    """Scores over the classes present in the ground truth.

    Attributes:
        miou, macc: means in [0, 1] over present classes.
        per_class: ``{name: {"iou", "acc", "points"}}`` for present classes.
        present: names of the classes present in GT (the ones averaged).
        confusion: the [C, C + 1] matrix.
        coverage: fraction of evaluated points reached by at least one Gaussian.
    """

    miou: float
    macc: float
    per_class: dict
    present: list
    confusion: np.ndarray
    coverage: float

    def to_dict(self) -> dict:
        return {"miou": self.miou, "macc": self.macc, "coverage": self.coverage, "per_class": self.per_class,
                "present": self.present}

    def table(self) -> str:
        lines = [f"{'class':<16}{'IoU':>8}{'Acc':>8}{'points':>10}"]
        for name in self.present:
            r = self.per_class[name]
            lines.append(f"{name:<16}{100 * r['iou']:8.2f}{100 * r['acc']:8.2f}{r['points']:10d}")
        lines.append(f"{'mean':<16}{100 * self.miou:8.2f}{100 * self.macc:8.2f}")
        return "\n".join(lines)


def segmentation_scores(confusion: np.ndarray, names: list[str]) -> SegmentationScores:
    """IoU = tp / (tp + fp + fn), Acc = tp / gt per class, averaged over classes present in GT."""
    C = len(names)
    if confusion.shape != (C, C + 1):
        raise FrameError("confusion", f"got shape {confusion.shape}, expected ({C}, {C + 1})")
    cm = confusion.astype(np.float64)
    tp = np.diag(cm[:, :C])
    gt = cm.sum(1)
    fp = cm[:, :C].sum(0) - tp
    present = gt > 0
    iou = tp / np.maximum(gt + fp, 1)  # gt = tp + fn (fn includes "none")
    acc = tp / np.maximum(gt, 1)
    per = {names[c]: {"iou": float(iou[c]), "acc": float(acc[c]), "points": int(gt[c])}
           for c in range(C) if present[c]}
    total = cm.sum()
    return SegmentationScores(
        miou=float(iou[present].mean()) if present.any() else 0.0,
        macc=float(acc[present].mean()) if present.any() else 0.0,
        per_class=per, present=[names[c] for c in range(C) if present[c]], confusion=confusion,
        coverage=float(1 - cm[:, C].sum() / total) if total else 0.0,
    )
