"""The 2D perception's own scores on a scene's label images: pixel accuracy and mIoU.

A perceived frame (mask ids + one feature per mask) labels each pixel with the class prompt its
mask's feature is closest to (cosine, the same prompts the 3D protocol uses); pixels without a mask
count as wrong. One [C, C + 1] confusion matrix over all scored frames (last column = no mask), so
the figures sit beside the 3D ones on the same classes.
"""

from __future__ import annotations

import numpy as np
import torch

from ..datasets.scannet import ScanNetDataset
from ..errors import FrameError
from ..frame import Frame
from .metrics import SegmentationScores, confusion_matrix, segmentation_scores


class PixelScorer:
    """Accumulates the 2D confusion matrix of a perception's frames.

    Args:
        class_ids: the evaluated class ids (label-image ids; the order defines the prediction index).
        class_names: their names (for the per-class table).
        class_embeddings: [C, D] prompt embeddings in the perception's space.
    """

    def __init__(self, class_ids: list[int], class_names: list[str], class_embeddings: torch.Tensor):
        if len(class_ids) != len(class_names) or not class_ids:
            raise FrameError("classes", f"got {len(class_ids)} ids and {len(class_names)} names, expected equal > 0")
        emb = torch.as_tensor(class_embeddings).float()
        if emb.ndim != 2 or emb.shape[0] != len(class_ids):
            raise FrameError("class_embeddings", f"got shape {tuple(emb.shape)}, expected [{len(class_ids)}, D]")
        self.names = list(class_names)
        self.emb = torch.nn.functional.normalize(emb, dim=1)
        lut = np.full(max(class_ids) + 1, -1, np.int64)
        lut[np.asarray(class_ids)] = np.arange(len(class_ids))
        self._lut = lut
        self.confusion = np.zeros((len(class_ids), len(class_ids) + 1), np.int64)
        self.frames = 0

    def add(self, instance_ids: torch.Tensor, features: torch.Tensor, semantic: np.ndarray) -> None:
        """One frame: ``instance_ids`` [H, W] int64 (-1 = none), ``features`` [M, D], ``semantic`` [H, W] class ids."""
        ids = torch.as_tensor(instance_ids).cpu().numpy().astype(np.int64)
        sem = np.asarray(semantic).astype(np.int64)
        if ids.shape != sem.shape:
            raise FrameError("instance_ids", f"got {ids.shape}, expected the label image's {sem.shape}")
        feats = torch.as_tensor(features).float().cpu()
        if feats.ndim != 2 or (feats.shape[0] and feats.shape[1] != self.emb.shape[1]):
            raise FrameError("features", f"got shape {tuple(feats.shape)}, expected [M, {self.emb.shape[1]}]")
        mask_class = (feats @ self.emb.T).argmax(1).numpy() if feats.shape[0] else np.zeros(0, np.int64)
        ok = (ids >= 0) & (ids < len(mask_class))
        pred = np.where(ok, mask_class[np.clip(ids, 0, max(len(mask_class) - 1, 0))] if len(mask_class) else -1, -1)
        gt = np.where((sem > 0) & (sem < len(self._lut)), self._lut[np.clip(sem, 0, len(self._lut) - 1)], -1)
        self.confusion += confusion_matrix(pred, gt, len(self.names))
        self.frames += 1

    def add_frame(self, frame: Frame, semantic: np.ndarray) -> None:
        if not frame.has_perception:
            raise FrameError("frame", "has no perception output (instance_ids / instance_features)")
        self.add(frame.instance_ids, frame.instance_features, semantic)

    def scores(self) -> SegmentationScores:
        """mIoU / mACC over present classes; ``coverage`` = fraction of scored pixels with a mask."""
        return segmentation_scores(self.confusion, self.names)

    @property
    def pixel_accuracy(self) -> float:
        """Correct pixels / evaluated GT pixels (pixels without a mask count as wrong)."""
        total = self.confusion.sum()
        return float(np.trace(self.confusion[:, :-1]) / total) if total else 0.0


class ScoredPerception:
    """A perception wrapper that scores every frame it processes against the scene's label images.

    Frames are matched to label images by timestamp (``ScanNetDataset.index_of_timestamp``). Same
    ``space`` / ``dim`` / ``encode_text`` as the wrapped perception, so a mapper cannot tell.
    """

    def __init__(self, perception, dataset: ScanNetDataset, scorer: PixelScorer):
        if not dataset.has_labels:
            raise FrameError("dataset", f"{dataset.root} has no label-filt/ and instance-filt/ images to score on")
        self.inner, self.dataset, self.scorer = perception, dataset, scorer
        self.space, self.dim = perception.space, perception.dim

    def encode_text(self, texts):
        return self.inner.encode_text(texts)

    def process(self, frame: Frame) -> Frame:
        out = self.inner.process(frame)
        i = self.dataset.index_of_timestamp(frame.timestamp)
        if i is None:
            raise FrameError("timestamp", f"got {frame.timestamp!r}: no labelled frame of {self.dataset.root}")
        if out.has_perception:
            self.scorer.add_frame(out, self.dataset.labels(i)[0])
        return out
