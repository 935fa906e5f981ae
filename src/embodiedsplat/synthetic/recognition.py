"""Recognition model of the realistic simulated perception: what an open-vocabulary 2D model gets wrong.

A real classifier repeats the same mistake on an object in every view (a dark chair is "sofa" from
everywhere), and its mask features are not class-name embeddings but mixtures: the object's class,
the class it resembles, what surrounds the mask (background bleeding into the crop) and noise. This
module holds the per-object part of that model, fixed once per scene and seed:

- the object's *confusable* class: drawn (deterministically from the seed and the instance id)
  from the object's nearest classes in text-embedding space and from the classes of the instances
  that touch it in the scene's instance images;
- the object's *confusion strength* beta: how much of the confusable its features carry. A fraction
  ``persistent`` of the objects are "hard" (beta > 1: the confusable dominates in most views, a
  persistent error); the others carry a little of it (beta < ``confusable_mix``).

Per-view variation (jitter of beta, per-view swaps to another candidate class, context and noise)
is applied by :class:`~embodiedsplat.synthetic.perception.SimulatedPerception` on top.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..datasets.scannet import ScanNetDataset

TEXT_NEIGHBOURS = 3
"""How many nearest classes (text-embedding cosine) are candidates of an object's confusable."""
SCAN_FRAMES = 60
"""At most this many (evenly spaced) label frames are scanned for instance classes and contacts."""
HARD_BETA = (1.15, 1.6)
"""Range of beta of a hard object (confusable weight relative to the true class's 1)."""


@dataclass(frozen=True)
class ObjectModel:
    """Per-object recognition of one instance: classes are indices into the perception's class list."""

    true_class: int
    confusable: int
    candidates: tuple[int, ...]
    """All confusable candidates (the per-view swaps draw from these)."""
    beta: float
    hard: bool


def _instance_classes_and_contacts(dataset: ScanNetDataset, lut: np.ndarray) -> tuple[dict, dict]:
    """Scan label frames: {instance: class index (majority)}, {instance: {touching instance: pixels}}."""
    n = len(dataset)
    picks = np.unique(np.linspace(0, n - 1, min(n, SCAN_FRAMES)).round().astype(int))
    votes: dict[int, dict[int, int]] = {}
    contacts: dict[int, dict[int, int]] = {}
    for i in picks.tolist():
        sem, ins = dataset.labels(i)
        sem = sem.astype(np.int64)
        ins = ins.astype(np.int64)
        cls = np.where((sem > 0) & (sem < len(lut)), lut[np.clip(sem, 0, len(lut) - 1)], -1)
        ok = (ins > 0) & (cls >= 0)
        if ok.any():
            code, cnt = np.unique(ins[ok] * (len(lut) + 1) + cls[ok], return_counts=True)
            for cd, c in zip(code.tolist(), cnt.tolist(), strict=True):
                o, k = divmod(cd, len(lut) + 1)
                votes.setdefault(o, {}).setdefault(k, 0)
                votes[o][k] += c
        lab = np.where(ok, ins, -1)
        a = np.concatenate([lab[:, :-1].ravel(), lab[:-1].ravel()])
        b = np.concatenate([lab[:, 1:].ravel(), lab[1:].ravel()])
        m = (a != b) & (a >= 0) & (b >= 0)
        if m.any():
            big = int(lab.max()) + 1
            code, cnt = np.unique(np.concatenate([a[m] * big + b[m], b[m] * big + a[m]]), return_counts=True)
            for cd, c in zip(code.tolist(), cnt.tolist(), strict=True):
                o, t = divmod(cd, big)
                contacts.setdefault(o, {}).setdefault(t, 0)
                contacts[o][t] += c
    classes = {o: max(v.items(), key=lambda kv: (kv[1], -kv[0]))[0] for o, v in votes.items()}
    return classes, contacts


class SceneRecognition:
    """Per-object recognition of a scene (deterministic in ``seed``; see the module docstring).

    Args:
        dataset: the scene (its ``label-filt/`` and ``instance-filt/`` images are scanned).
        lut: [max id + 1] int64 class id -> class index (-1 = not a known class).
        class_embeddings: [C, D] float32 unit text embeddings of the class list.
        seed: the perception's seed.
        persistent: fraction of objects that are hard (a persistent error).
        confusable_mix: upper bound of beta of the other objects.
    """

    def __init__(self, dataset: ScanNetDataset, lut: np.ndarray, class_embeddings: torch.Tensor, seed: int,
                 persistent: float, confusable_mix: float):
        self.seed, self.persistent, self.confusable_mix = int(seed), float(persistent), float(confusable_mix)
        E = class_embeddings.double()
        sim = (E @ E.T).numpy()
        np.fill_diagonal(sim, -np.inf)
        k = min(TEXT_NEIGHBOURS, max(len(sim) - 1, 0))
        # ties broken by class index (argsort is stable on the negated similarity)
        self._neighbours = [tuple(np.argsort(-row, kind="stable")[:k].tolist()) for row in sim]
        self._classes, self._contacts = _instance_classes_and_contacts(dataset, lut)
        self._cache: dict[tuple[int, int], ObjectModel] = {}

    def object(self, instance: int, true_class: int) -> ObjectModel:
        """The model of ``instance`` (an instance id of the label images) seen as ``true_class``.

        The class comes from the view (an instance the scan never saw still gets a model, from its
        text neighbours alone); the draw depends only on the seed and the instance id.
        """
        key = (int(instance), int(true_class))
        got = self._cache.get(key)
        if got is not None:
            return got
        rng = np.random.default_rng([self.seed, 7919, int(instance)])
        touching = sorted({self._classes[t] for t in self._contacts.get(int(instance), {})
                           if t in self._classes and self._classes[t] != true_class})
        near = [c for c in self._neighbours[true_class] if c != true_class]
        candidates = tuple(dict.fromkeys(near + touching))  # ordered, unique
        u_source, u_pick, u_hard, u_beta = rng.random(4)
        if not candidates:
            model = ObjectModel(true_class, true_class, (), 0.0, False)
        else:
            pool = touching if (touching and u_source < 0.5) else near or touching
            confusable = pool[min(int(u_pick * len(pool)), len(pool) - 1)]
            hard = bool(u_hard < self.persistent)
            lo, hi = HARD_BETA if hard else (0.0, self.confusable_mix)
            model = ObjectModel(true_class, int(confusable), candidates, float(lo + (hi - lo) * u_beta), hard)
        self._cache[key] = model
        return model
