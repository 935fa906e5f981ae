"""Simulated 2D perception from ground-truth label images, with controllable, realistic faults.

Masks come from the scene's instance (and, when present, part) label images; each mask's feature is
the real text encoder's embedding of the class name(s) it covers, so text queries go through the
same encoder as a real open-vocabulary pipeline would. Faults (all per view, deterministic in the
seed and the frame id):

- over-segmentation: a mask split in two along a random line through its centroid;
- under-segmentation: a mask merged with an adjacent one (its feature is the area-weighted mix);
- eroded boundaries: pixels within ``erosion_px`` of a mask border get no mask;
- per-view class confusion: the mask's class replaced by a confusable one (table -> desk, ...);
- view-inconsistent granularity: an object segmented into its parts in some views (part masks carry
  a feature mixed with the part's own name, e.g. "table leg": the FastSAM failure of supp. B.1);
- missed masks and feature noise (isotropic, relative norm ``feature_noise``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..datasets.base import load_uint16
from ..datasets.labels import read_class_list
from ..datasets.scannet import ScanNetDataset
from ..errors import ConfigError, FrameError
from ..frame import Frame
from ..perception.base import Perception
from ..perception.registry import register_backend

SPACE = "simulated-minilm"

CONFUSABLE: dict[str, tuple[str, ...]] = {
    "wall": ("door", "curtain"), "floor": ("wall",), "ceiling": ("wall",), "cabinet": ("counter", "bookshelf"),
    "bed": ("sofa",), "chair": ("sofa", "table"), "sofa": ("chair", "bed"), "table": ("desk", "counter"),
    "door": ("wall", "cabinet"), "window": ("picture", "curtain"), "bookshelf": ("cabinet",),
    "picture": ("window", "television"), "counter": ("table", "cabinet"), "desk": ("table",),
    "curtain": ("window", "wall"), "pillow": ("bed", "sofa"), "refrigerator": ("cabinet", "door"),
    "television": ("picture", "window"), "toilet": ("sink",), "sink": ("counter", "toilet"),
    "lamp": ("television",),
}


@dataclass(frozen=True)
class Faults:
    """Fault levels of the simulated perception (probabilities per mask per view unless noted).

    The defaults are the benchmark's "default faults": noisy enough that fusing views matters
    (single views are wrong on ~1 mask in 4) but not hopeless.
    """

    over_segmentation: float = 0.15
    under_segmentation: float = 0.10
    erosion_px: int = 2
    confusion: float = 0.10
    part_masks: float = 0.30
    """Probability that a multi-part object is segmented into its parts in a view."""
    part_feature_mix: float = 0.5
    """Weight of the part name's embedding in a part mask's feature (0 = pure class)."""
    miss: float = 0.05
    feature_noise: float = 0.35
    """Norm of the isotropic Gaussian noise added to a unit feature (before renormalising)."""
    min_area: int = 30
    """Masks smaller than this many pixels (after erosion) are dropped."""

    def __post_init__(self) -> None:
        for name in ("over_segmentation", "under_segmentation", "confusion", "part_masks", "part_feature_mix",
                     "miss"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= 1):
                raise ConfigError(f"faults.{name}", f"got {v!r}, expected a probability in [0, 1]")
        for name in ("erosion_px", "min_area"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise ConfigError(f"faults.{name}", f"got {v!r}, expected an integer >= 0")
        if not (isinstance(self.feature_noise, (int, float)) and self.feature_noise >= 0):
            raise ConfigError("faults.feature_noise", f"got {self.feature_noise!r}, expected >= 0")

    @classmethod
    def none(cls) -> Faults:
        """A perfect perception (ground-truth instance masks, clean class-name features)."""
        return cls(0.0, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)

    @classmethod
    def from_dict(cls, values: dict) -> Faults:
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"faults.{unknown[0]}", f"unknown fault (known: {', '.join(sorted(known))})")
        return cls(**values)


def _compact(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Labels (any ints, < 0 = none) -> (0..M-1 with -1 none, [M] original values)."""
    flat = labels.reshape(-1)
    valid = flat >= 0
    uniq, inv = np.unique(flat[valid], return_inverse=True)
    out = np.full(flat.shape, -1, np.int64)
    out[valid] = inv
    return out.reshape(labels.shape), uniq


def _boundary(labels: np.ndarray, radius: int) -> np.ndarray:
    """[H, W] bool: pixels within ``radius`` (4-connected steps) of a different label."""
    t = torch.from_numpy(labels)[None, None].double()
    hi = F.max_pool2d(t, 2 * radius + 1, 1, radius)
    lo = -F.max_pool2d(-t, 2 * radius + 1, 1, radius)
    return (hi != lo)[0, 0].numpy()


def _adjacent_pairs(labels: np.ndarray) -> np.ndarray:
    """[P, 2] unique pairs (a, b), a != b, of labels >= 0 touching horizontally or vertically."""
    a = np.concatenate([labels[:, :-1].ravel(), labels[:-1].ravel()])
    b = np.concatenate([labels[:, 1:].ravel(), labels[1:].ravel()])
    m = (a != b) & (a >= 0) & (b >= 0)
    a, b = a[m], b[m]
    n = int(max(labels.max(), 0)) + 1
    code = np.unique(np.concatenate([a * n + b, b * n + a]))
    return np.stack([code // n, code % n], 1)


class _Vocabulary:
    """Text embeddings of class and part names, computed once per name."""

    def __init__(self, encode):
        self._encode = encode
        self._cache: dict[str, torch.Tensor] = {}

    def __call__(self, names: list[str]) -> torch.Tensor:
        missing = sorted({n for n in names if n not in self._cache})
        if missing:
            for n, e in zip(missing, self._encode(missing), strict=True):
                self._cache[n] = e.float()
        return torch.stack([self._cache[n] for n in names]) if names else torch.zeros(0, 0)


class SimulatedPerception(Perception):
    """Perception of a synthetic (or any labelled ScanNet-export) scene from its label images.

    Frames are matched to the scene's label images by timestamp (``frame_id / fps`` as the
    :class:`~embodiedsplat.datasets.ScanNetDataset` reader produces them).

    Args:
        scene_dir: the scene folder (``label-filt/``, ``instance-filt/``, ``classes.txt``; optional
            ``part-filt/`` and ``scene.json`` for part masks).
        faults: fault levels (default :class:`Faults`); ``Faults.none()`` for a perfect perception.
        seed: seed of the per-view faults.
        text_encoder: object with ``encode(list[str]) -> [Q, D]`` unit rows and ``dim``; default
            the bundled all-MiniLM-L6-v2 (offline).
        feature_template: how a class name becomes the text whose embedding is a mask's feature.
        classes: {id: name}; default ``classes.txt`` of the scene.
    """

    def __init__(self, scene_dir: str | os.PathLike, faults: Faults | None = None, seed: int = 0,
                 text_encoder=None, feature_template: str = "{}", classes: dict[int, str] | None = None,
                 device: str = "cpu"):
        if text_encoder is None:
            from ..perception.text import MiniLMTextEncoder

            text_encoder = MiniLMTextEncoder(device=device)
        super().__init__(None, None, text_encoder, SPACE, dim=int(text_encoder.dim))
        self.root = Path(scene_dir)
        self.dataset = ScanNetDataset(self.root)
        if not self.dataset.has_labels:
            raise FrameError("scene_dir", f"{self.root} has no label-filt/ and instance-filt/ images")
        self.faults = faults or Faults()
        self.seed = int(seed)
        if "{}" not in feature_template:
            raise ConfigError("feature_template", f"got {feature_template!r}, expected a template with '{{}}'")
        self.feature_template = feature_template
        self.classes = classes or read_class_list(self.root / "classes.txt")
        self.part_names: dict[int, str] = {}
        meta = self.root / "scene.json"
        if meta.is_file():
            self.part_names = {int(p["id"]): str(p["name"]) for p in json.loads(meta.read_text()).get("parts", [])}
        self._has_parts = (self.root / "part-filt").is_dir() and bool(self.part_names)
        self._vocab = _Vocabulary(text_encoder.encode)
        ids = sorted(self.classes)
        self._class_ids = np.asarray(ids, np.int64)
        self._class_names = [self.classes[i] for i in ids]
        lut = np.full(max(ids) + 1, -1, np.int64)
        lut[self._class_ids] = np.arange(len(ids))
        self._lut = lut
        partners = []
        for name in self._class_names:
            options = [self._class_names.index(o) for o in CONFUSABLE.get(name, ()) if o in self._class_names]
            partners.append(options)
        self._partners = partners
        # embed the whole vocabulary once (one encoder call)
        self._vocab([feature_template.format(n) for n in self._class_names] + sorted(set(self.part_names.values()))
                    + ["object part"])

    # ------------------------------------------------------------------------------------------
    def labels_of(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, int]:
        """(semantic, instance, part or None, frame id) images of the scene frame ``frame`` shows."""
        i = self.dataset.index_of_timestamp(frame.timestamp)
        if i is None:
            raise FrameError("timestamp", f"got {frame.timestamp!r}: no frame of {self.root} has this timestamp "
                             f"(expected frame_id / {self.dataset.fps})")
        sem, ins = self.dataset.labels(i)
        if sem.shape != (frame.height, frame.width):
            raise FrameError("frame", f"got {frame.width}x{frame.height}, expected the scene's "
                             f"{sem.shape[1]}x{sem.shape[0]}")
        n = self.dataset.frame_ids[i]
        part = None
        if self._has_parts and (self.root / "part-filt" / f"{n}.png").exists():
            part = load_uint16(self.root / "part-filt" / f"{n}.png", self.dataset.size).astype(np.int64)
        return sem, ins, part, n

    def process(self, frame: Frame) -> Frame:
        if not isinstance(frame, Frame):
            raise FrameError("frame", f"got {type(frame).__name__}, expected embodiedsplat.Frame")
        sem, ins, part, n = self.labels_of(frame)
        ids, feats = self.simulate(sem, ins, part, np.random.default_rng([self.seed, n]))
        return frame.with_perception(torch.from_numpy(ids), feats, self.space)

    def simulate(self, sem: np.ndarray, ins: np.ndarray, part: np.ndarray | None,
                 rng: np.random.Generator) -> tuple[np.ndarray, torch.Tensor]:
        """Label images -> ([H, W] int64 mask ids, -1 none; [M, D] float32 unit features).

        Args:
            sem: [H, W] int class ids (0 = unlabelled); ins: [H, W] int instance ids (0 = none);
            part: optional [H, W] int part ids (0 = none).
        """
        fl = self.faults
        H, W = sem.shape
        cls_idx = np.where((sem > 0) & (sem < len(self._lut)), self._lut[np.clip(sem, 0, len(self._lut) - 1)], -1)
        seg = np.where((ins > 0) & (cls_idx >= 0), ins, -1).astype(np.int64)
        seg, _ = _compact(seg)
        # view-inconsistent granularity: some multi-part objects come as part masks
        part_of_mask = None
        if part is not None and fl.part_masks > 0 and seg.max() >= 0:
            m = int(seg.max()) + 1
            n_parts = np.zeros(m, np.int64)
            v = seg >= 0
            code = np.unique(seg[v] * (int(part.max()) + 1) + part[v])
            np.add.at(n_parts, code // (int(part.max()) + 1), 1)
            as_parts = (n_parts > 1) & (rng.random(m) < fl.part_masks)
            split = (seg >= 0) & as_parts[np.clip(seg, 0, None)]
            seg = np.where(split, m + part, seg)
            part_of_mask = split
        seg, orig = _compact(seg)
        # over-segmentation: split along a random line through the centroid
        m = int(seg.max()) + 1
        if m > 0 and fl.over_segmentation > 0:
            yy, xx = np.mgrid[0:H, 0:W]
            v = seg >= 0
            cnt = np.bincount(seg[v], minlength=m).clip(min=1)
            cx = np.bincount(seg[v], xx[v], minlength=m) / cnt
            cy = np.bincount(seg[v], yy[v], minlength=m) / cnt
            ang = rng.uniform(0, np.pi, m)
            do = rng.random(m) < fl.over_segmentation
            s = np.clip(seg, 0, None)
            side = ((xx - cx[s]) * np.cos(ang[s]) + (yy - cy[s]) * np.sin(ang[s])) > 0
            seg = np.where(v, seg * 2 + (do[s] & side), -1)
            if part_of_mask is not None:
                part_of_mask = part_of_mask & v
            seg, _ = _compact(seg)
        # under-segmentation: merge a mask into a random neighbour
        m = int(seg.max()) + 1
        if m > 1 and fl.under_segmentation > 0:
            pairs = _adjacent_pairs(seg)
            target = np.arange(m)
            chosen = rng.random(m) < fl.under_segmentation
            if len(pairs):
                order = rng.permutation(len(pairs))
                pairs = pairs[order]
                first = np.full(m, -1)
                first[pairs[::-1, 0]] = pairs[::-1, 1]  # some neighbour of each mask
                merge = chosen & (first >= 0)
                target[merge] = first[merge]
                target = target[target]  # one level of chaining is enough for a few merges
            seg = np.where(seg >= 0, target[np.clip(seg, 0, None)], -1)
            seg, _ = _compact(seg)
        # eroded boundaries and image border
        if fl.erosion_px > 0:
            seg = np.where(_boundary(seg, fl.erosion_px), -1, seg)
        # misses and small masks
        m = int(seg.max()) + 1
        if m > 0:
            area = np.bincount(seg[seg >= 0], minlength=m)
            drop = (area < max(fl.min_area, 1)) | (rng.random(m) < fl.miss)
            seg = np.where((seg >= 0) & ~drop[np.clip(seg, 0, None)], seg, -1)
            seg, _ = _compact(seg)
        m = int(seg.max()) + 1
        if m == 0:
            return seg, torch.zeros(0, self.dim)
        return seg, self._features(seg, cls_idx, part if part_of_mask is not None else None, part_of_mask, m, rng)

    def _features(self, seg, cls_idx, part, part_of_mask, m: int, rng) -> torch.Tensor:
        fl = self.faults
        C = len(self._class_names)
        v = (seg >= 0) & (cls_idx >= 0)
        hist = np.bincount(seg[v] * C + cls_idx[v], minlength=m * C).reshape(m, C).astype(np.float64)
        dominant = hist.argmax(1)
        confused = rng.random(m) < fl.confusion
        for k in np.nonzero(confused)[0]:  # a few masks per view
            options = self._partners[dominant[k]]
            if options:
                new = options[rng.integers(len(options))]
                hist[k, new] += hist[k, dominant[k]]
                hist[k, dominant[k]] = 0
        frac = hist / hist.sum(1, keepdims=True).clip(min=1)
        E = self._vocab([self.feature_template.format(n) for n in self._class_names])  # [C, D]
        feats = torch.from_numpy(frac).float() @ E
        if part is not None and fl.part_feature_mix > 0:
            pm = np.bincount(seg[part_of_mask & (seg >= 0)], minlength=m) > 0
            idx = np.nonzero(pm)[0]
            if len(idx):
                # the part each such mask mostly covers
                sel = part_of_mask & (seg >= 0)
                npart = int(part.max()) + 1
                code, counts = np.unique(seg[sel] * npart + part[sel], return_counts=True)
                best = {}
                for cd, c in zip(code.tolist(), counts.tolist(), strict=True):
                    k, p = divmod(cd, npart)
                    if c > best.get(k, (0, 0))[1]:
                        best[k] = (p, c)
                ks = sorted(best)
                names = [self.part_names.get(best[k][0], "object part") for k in ks]
                P = self._vocab(names)
                kt = torch.as_tensor(ks)
                mix = fl.part_feature_mix
                feats[kt] = (1 - mix) * F.normalize(feats[kt], dim=1) + mix * P
        feats = F.normalize(feats, dim=1)
        if fl.feature_noise > 0:
            noise = torch.from_numpy(rng.normal(size=(m, self.dim))).float() / np.sqrt(self.dim)
            feats = F.normalize(feats + fl.feature_noise * noise, dim=1)
        return feats.contiguous()


def _factory(device: str = "cpu", scene_dir: str | None = None, faults: dict | Faults | None = None, seed: int = 0,
             feature_template: str = "{}") -> SimulatedPerception:
    if scene_dir is None:
        raise ConfigError("scene_dir", "missing: the simulated perception reads the scene's label images")
    if isinstance(faults, dict):
        faults = Faults.from_dict(faults)
    return SimulatedPerception(scene_dir, faults, seed, feature_template=feature_template, device=device)


def register() -> None:
    """Register ``"simulated"`` with :func:`embodiedsplat.perception.register_backend` (idempotent).

    Called once by ``embodiedsplat.synthetic`` at import: the only place the name is registered."""
    register_backend("simulated", _factory)
