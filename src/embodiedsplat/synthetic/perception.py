"""Simulated 2D perception from ground-truth label images, with controllable, realistic faults.

Masks come from the scene's instance (and, when present, part) label images and their features live
in the real text encoder's space, so text queries go through the same encoder as a real
open-vocabulary pipeline would. Two modes:

- ``"realistic"`` (the default): behaves like an open-vocabulary 2D model. Each object has a
  confusable class (text-embedding neighbours and the classes that touch it in the scene,
  :mod:`~embodiedsplat.synthetic.recognition`) and a persistent confusion strength, so some objects
  are mislabelled the same way in every view; on top, per-view swaps to another candidate class. A
  mask's feature mixes its objects' classes with their confusables, the classes of the masks around
  it (context) and noise: it is never a clean class-name embedding, and every fault acts under
  every classify rule. Masks can be partial, merged, split, eroded, missed; small objects are missed
  at distance.
- ``"oracle"`` (the previous benchmark): a mask's feature is the area-weighted mix of the embeddings
  of the true class names it covers, with per-view confusion; a label oracle with segmentation faults.

Segmentation faults (both modes, per view, deterministic in the seed and the frame id):

- over-segmentation: a mask split in two along a random line through its centroid;
- under-segmentation: a mask merged with an adjacent one (its feature is the area-weighted mix);
- eroded boundaries: pixels within ``erosion_px`` of a mask border get no mask;
- view-inconsistent granularity: an object segmented into its parts in some views (part masks carry
  a feature mixed with the part's own name, e.g. "table leg": the FastSAM failure of supp. B.1).
  Parts come from ``part-filt/`` (names from ``scene.json``) or, on scenes without part labels, from
  splitting the object's mask into pieces along a random axis (named "object part"); see
  ``part_source``;
- missed masks; feature noise (isotropic, relative norm ``feature_noise``).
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
from ..evaluation.classes import NYU40
from ..frame import Frame
from ..perception.base import Perception
from ..perception.registry import register_backend
from .recognition import SceneRecognition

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


MODES = ("realistic", "oracle")
PART_SOURCES = ("auto", "labels", "split")


@dataclass(frozen=True)
class Faults:
    """Fault levels of the simulated perception (probabilities per mask per view unless noted).

    The defaults are the benchmark's "default faults". The fields after ``min_area`` act in the
    realistic mode only (the oracle keeps its class-name features).
    """

    over_segmentation: float = 0.15
    under_segmentation: float = 0.10
    erosion_px: int = 2
    confusion: float = 0.10
    """Per-view class confusion: the oracle replaces the class by a confusable one; the realistic
    mode swaps an object's confusable for another candidate and weights it like a hard object's."""
    part_masks: float = 0.30
    """Probability that a multi-part object is segmented into its parts in a view."""
    part_feature_mix: float = 0.5
    """Weight of the part name's embedding in a part mask's feature (0 = pure class)."""
    miss: float = 0.05
    feature_noise: float = 0.35
    """Norm of the Gaussian noise added to a unit feature (before renormalising); in the realistic
    mode it lies along a random mix of class directions, plus an isotropic part of the same scale."""
    min_area: int = 30
    """Masks smaller than this many pixels (after erosion) are dropped."""
    persistent: float = 0.3
    """Fraction of objects that are hard: their confusable dominates their features in most views."""
    confusable_mix: float = 0.6
    """Upper bound of the confusable's weight (relative to the true class's 1) of the other objects."""
    view_jitter: float = 0.2
    """Standard deviation of an object's confusable weight from view to view."""
    context_mix: float = 0.45
    """Weight of the classes of the surrounding masks (by contact length) in a mask's feature."""
    partial: float = 0.15
    """Probability that a mask covers only part of its object (the rest gets no mask)."""
    small_area: float = 0.004
    """Masks below this fraction of the image whose mean depth exceeds ``far_depth`` are missed."""
    far_depth: float = 2.5
    """Metres (see ``small_area``)."""

    def __post_init__(self) -> None:
        for name in ("over_segmentation", "under_segmentation", "confusion", "part_masks", "part_feature_mix",
                     "miss", "persistent", "partial", "small_area"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= 1):
                raise ConfigError(f"faults.{name}", f"got {v!r}, expected a probability in [0, 1]")
        for name in ("erosion_px", "min_area"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
                raise ConfigError(f"faults.{name}", f"got {v!r}, expected an integer >= 0")
        for name in ("feature_noise", "confusable_mix", "view_jitter", "context_mix", "far_depth"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and 0 <= v <= 100):
                raise ConfigError(f"faults.{name}", f"got {v!r}, expected a finite number in [0, 100]")

    @classmethod
    def none(cls) -> Faults:
        """A perfect perception (ground-truth instance masks, clean class-name features)."""
        return cls(**{name: 0 if name in ("erosion_px", "min_area") else 0.0 for name in cls.__dataclass_fields__})

    @classmethod
    def strong(cls) -> Faults:
        """The benchmark's "strong faults": about twice the default fault rates, 40% of the objects hard."""
        return cls(over_segmentation=0.3, under_segmentation=0.2, erosion_px=3, confusion=0.2, part_masks=0.5,
                   miss=0.1, feature_noise=0.6, persistent=0.4, partial=0.3, context_mix=0.6)

    @classmethod
    def from_dict(cls, values: dict) -> Faults:
        if not isinstance(values, dict):
            raise ConfigError("faults", f"got {type(values).__name__}, expected a JSON object of fault levels")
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
        scene_dir: the scene folder (``label-filt/``, ``instance-filt/``; optional ``classes.txt``
            (default: NYU40 names, ScanNet's ``label-filt`` ids), ``part-filt/`` and ``scene.json``).
        faults: fault levels (default :class:`Faults`); ``Faults.none()`` for a perfect perception.
        seed: seed of the faults (per object and per view).
        text_encoder: object with ``encode(list[str]) -> [Q, D]`` unit rows and ``dim``; default
            the bundled all-MiniLM-L6-v2 (offline).
        feature_template: how a class name becomes the text whose embedding is a mask's feature.
        classes: {id: name}; default ``classes.txt`` of the scene.
        mode: ``"realistic"`` (default) or ``"oracle"`` (see the module docstring).
        part_source: where the part-mask fault gets parts: ``"labels"`` (``part-filt/``; raises if
            the scene has none), ``"split"`` (pieces of the object's mask, any scene) or ``"auto"``
            (labels when the scene has them, else split). The resolved source is ``self.part_source``.
    """

    def __init__(self, scene_dir: str | os.PathLike, faults: Faults | None = None, seed: int = 0,
                 text_encoder=None, feature_template: str = "{}", classes: dict[int, str] | None = None,
                 device: str = "cpu", mode: str = "realistic", part_source: str = "auto"):
        if mode not in MODES:
            raise ConfigError("sim_mode", f"got {mode!r}, expected one of {', '.join(MODES)}")
        if part_source not in PART_SOURCES:
            raise ConfigError("part_source", f"got {part_source!r}, expected one of {', '.join(PART_SOURCES)}")
        if faults is not None and not isinstance(faults, Faults):
            raise ConfigError("faults", f"got {type(faults).__name__}, expected synthetic.perception.Faults")
        if text_encoder is None:
            from ..perception.text import MiniLMTextEncoder

            text_encoder = MiniLMTextEncoder(device=device)
        super().__init__(None, None, text_encoder, SPACE, dim=int(text_encoder.dim))
        self.root = Path(scene_dir)
        self.dataset = ScanNetDataset(self.root)
        if not self.dataset.has_labels:
            raise FrameError("scene_dir", f"{self.root} has no label-filt/ and instance-filt/ images")
        self.mode = mode
        self.faults = faults or Faults()
        self.seed = int(seed)
        if "{}" not in feature_template:
            raise ConfigError("feature_template", f"got {feature_template!r}, expected a template with '{{}}'")
        self.feature_template = feature_template
        if classes is None:
            path = self.root / "classes.txt"
            classes = read_class_list(path) if path.is_file() else dict(NYU40)
        self.classes = classes
        self.part_names: dict[int, str] = {}
        meta = self.root / "scene.json"
        if meta.is_file():
            self.part_names = {int(p["id"]): str(p["name"]) for p in json.loads(meta.read_text()).get("parts", [])}
        has_part_labels = (self.root / "part-filt").is_dir()
        if part_source == "labels" and not has_part_labels:
            raise ConfigError("part_source", f"'labels' needs {self.root / 'part-filt'}/ (use 'split' or 'auto')")
        self.part_source = "labels" if part_source == "labels" or (part_source == "auto" and has_part_labels) else "split"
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
        self.recognition = None
        if mode == "realistic":
            fl = self.faults
            self.recognition = SceneRecognition(self.dataset, self._lut, self._class_embeddings(), self.seed,
                                                fl.persistent, fl.confusable_mix)

    def _class_embeddings(self) -> torch.Tensor:
        """[C, D] float32 embeddings of the class list (through ``feature_template``)."""
        return self._vocab([self.feature_template.format(n) for n in self._class_names])

    # ------------------------------------------------------------------------------------------
    def labels_of(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, int]:
        """(semantic, instance, part or None, frame id) images of the scene frame ``frame`` shows.

        With part labels as the part source, a frame without its ``part-filt`` image raises."""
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
        if self.part_source == "labels" and self.faults.part_masks > 0:
            path = self.root / "part-filt" / f"{n}.png"
            if not path.exists():
                raise FrameError("part-filt", f"{path} is missing (part_source 'labels'; use 'split')")
            part = load_uint16(path, self.dataset.size).astype(np.int64)
        return sem, ins, part, n

    def process(self, frame: Frame) -> Frame:
        if not isinstance(frame, Frame):
            raise FrameError("frame", f"got {type(frame).__name__}, expected embodiedsplat.Frame")
        sem, ins, part, n = self.labels_of(frame)
        ids, feats = self.simulate(sem, ins, part, np.random.default_rng([self.seed, n]), frame.depth.numpy())
        return frame.with_perception(torch.from_numpy(ids), feats, self.space)

    def _split_parts(self, seg: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """[H, W] part ids (0 = none) cutting each object mask into 3 pieces along a random axis
        (masks under 4 ``min_area`` stay one piece): the part source of scenes without part labels."""
        m = int(seg.max()) + 1
        H, W = seg.shape
        yy, xx = np.mgrid[0:H, 0:W]
        v = seg >= 0
        s = np.clip(seg, 0, None)
        cnt = np.bincount(seg[v], minlength=m).astype(np.float64)
        c = cnt.clip(min=1)
        ang = rng.uniform(0, np.pi, m)
        proj = (xx - (np.bincount(seg[v], xx[v], minlength=m) / c)[s]) * np.cos(ang[s]) + \
            (yy - (np.bincount(seg[v], yy[v], minlength=m) / c)[s]) * np.sin(ang[s])
        sd = np.sqrt(np.bincount(seg[v], proj[v] ** 2, minlength=m) / c).clip(min=1e-9)
        piece = np.digitize(proj / sd[s], (-0.43, 0.43))  # terciles of a Gaussian spread
        piece = np.where((cnt >= 4 * max(self.faults.min_area, 1))[s], piece, 0)
        return np.where(v, s * 3 + piece + 1, 0).astype(np.int64)

    def simulate(self, sem: np.ndarray, ins: np.ndarray, part: np.ndarray | None,
                 rng: np.random.Generator, depth: np.ndarray | None = None) -> tuple[np.ndarray, torch.Tensor]:
        """Label images -> ([H, W] int64 mask ids, -1 none; [M, D] float32 unit features).

        Args:
            sem: [H, W] int class ids (0 = unlabelled); ins: [H, W] int instance ids (0 = none);
            part: optional [H, W] int part ids (0 = none; with ``part_source`` "split", ignored);
            depth: [H, W] float metres (0 = hole) for the small-objects-at-distance fault of the
                realistic mode (required there when ``small_area`` > 0).
        """
        fl = self.faults
        H, W = sem.shape
        sem = sem.astype(np.int64)
        ins = ins.astype(np.int64)
        realistic = self.mode == "realistic"
        if realistic and fl.small_area > 0 and depth is None:
            raise FrameError("depth", "the realistic mode's small-object fault needs the frame's depth")
        cls_idx = np.where((sem > 0) & (sem < len(self._lut)), self._lut[np.clip(sem, 0, len(self._lut) - 1)], -1)
        seg = np.where((ins > 0) & (cls_idx >= 0), ins, -1).astype(np.int64)
        seg, _ = _compact(seg)
        obj = seg.copy()  # the object (compact instance) of every labelled pixel, for the realistic features
        if fl.part_masks > 0 and seg.max() >= 0 and self.part_source == "split":
            part = self._split_parts(seg, rng)
        elif fl.part_masks == 0:
            part = None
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
        yy, xx = np.mgrid[0:H, 0:W]
        # partial masks (realistic): the part of a mask beyond a random line gets no mask
        m = int(seg.max()) + 1
        if realistic and m > 0 and fl.partial > 0:
            v = seg >= 0
            s = np.clip(seg, 0, None)
            cnt = np.bincount(seg[v], minlength=m).clip(min=1)
            ang = rng.uniform(0, 2 * np.pi, m)
            cut = rng.uniform(0.0, 0.8, m)  # in standard deviations: removes ~20-50% of the mask
            do = rng.random(m) < fl.partial
            proj = (xx - (np.bincount(seg[v], xx[v], minlength=m) / cnt)[s]) * np.cos(ang[s]) + \
                (yy - (np.bincount(seg[v], yy[v], minlength=m) / cnt)[s]) * np.sin(ang[s])
            sd = np.sqrt(np.bincount(seg[v], proj[v] ** 2, minlength=m) / cnt).clip(min=1e-9)
            seg = np.where(v & do[s] & (proj < -cut[s] * sd[s]), -1, seg)
            seg, _ = _compact(seg)
        # over-segmentation: split along a random line through the centroid
        m = int(seg.max()) + 1
        if m > 0 and fl.over_segmentation > 0:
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
        # misses, small masks, and (realistic) small objects at distance
        m = int(seg.max()) + 1
        if m > 0:
            v = seg >= 0
            area = np.bincount(seg[v], minlength=m)
            drop = (area < max(fl.min_area, 1)) | (rng.random(m) < fl.miss)
            if realistic and fl.small_area > 0:
                d = np.asarray(depth, np.float64)
                dv = v & np.isfinite(d) & (d > 0)
                mean_d = np.bincount(seg[dv], d[dv], minlength=m) / np.bincount(seg[dv], minlength=m).clip(min=1)
                drop |= (area < fl.small_area * H * W) & (mean_d > fl.far_depth)
            seg = np.where(v & ~drop[np.clip(seg, 0, None)], seg, -1)
            seg, _ = _compact(seg)
        m = int(seg.max()) + 1
        if m == 0:
            return seg, torch.zeros(0, self.dim)
        part_img = part if part_of_mask is not None else None
        if realistic:
            return seg, self._realistic_features(seg, obj, cls_idx, ins, part_img, part_of_mask, m, rng)
        return seg, self._features(seg, cls_idx, part_img, part_of_mask, m, rng)

    def _mix_parts(self, feats, seg, part, part_of_mask, m: int) -> torch.Tensor:
        """Part masks: mix the feature with the embedding of the part each mostly covers."""
        fl = self.faults
        if part is None or fl.part_feature_mix <= 0:
            return feats
        sel = part_of_mask & (seg >= 0)
        if not sel.any():
            return feats
        npart = int(part.max()) + 1
        code, counts = np.unique(seg[sel] * npart + part[sel], return_counts=True)
        best = {}
        for cd, c in zip(code.tolist(), counts.tolist(), strict=True):
            k, p = divmod(cd, npart)
            if c > best.get(k, (0, 0))[1]:
                best[k] = (p, c)
        ks = sorted(best)
        names = [self.part_names.get(best[k][0], "object part") if self.part_source == "labels" else "object part"
                 for k in ks]
        P = self._vocab(names)
        kt = torch.as_tensor(ks)
        mix = fl.part_feature_mix
        feats = feats.clone()
        feats[kt] = (1 - mix) * F.normalize(feats[kt], dim=1) + mix * P
        return feats

    def _noisy(self, feats: torch.Tensor, m: int, rng) -> torch.Tensor:
        """Add noise of norm ``feature_noise``. Oracle: isotropic. Realistic: a random mix of class
        directions (a classifier's score noise; isotropic noise in D = 384 barely moves cosines
        between class prompts, so it would act on no classify rule), plus the isotropic part."""
        feats = F.normalize(feats, dim=1)
        if self.faults.feature_noise > 0:
            noise = torch.from_numpy(rng.normal(size=(m, self.dim))).float() / np.sqrt(self.dim)
            if self.mode == "realistic":
                E = self._class_embeddings()
                g = torch.from_numpy(rng.normal(size=(m, E.shape[0]))).float()
                noise = F.normalize(g @ E, dim=1) + noise
            feats = F.normalize(feats + self.faults.feature_noise * noise, dim=1)
        return feats.contiguous()

    def _features(self, seg, cls_idx, part, part_of_mask, m: int, rng) -> torch.Tensor:
        """Oracle features: the area-weighted mix of the true class names' embeddings (per-view confusion)."""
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
        feats = torch.from_numpy(frac).float() @ self._class_embeddings()
        feats = self._mix_parts(feats, seg, part, part_of_mask, m)
        return self._noisy(feats, m, rng)

    def _realistic_features(self, seg, obj, cls_idx, ins, part, part_of_mask, m: int, rng) -> torch.Tensor:
        """Realistic features: per object, its class plus its (persistent) confusable; per mask the
        area mix of its objects, plus context (the classes of touching masks) and noise."""
        fl = self.faults
        E = self._class_embeddings().double()  # [C, D]
        v = (seg >= 0) & (obj >= 0)
        n_obj = int(obj.max()) + 1
        # each object of the view: its instance id and its majority class in this view
        C = len(self._class_names)
        ok = obj >= 0
        hist_c = np.bincount(obj[ok] * C + cls_idx[ok], minlength=n_obj * C).reshape(n_obj, C)
        obj_cls = hist_c.argmax(1)
        obj_ins = np.zeros(n_obj, np.int64)
        obj_ins[obj[ok]] = ins[ok]
        # one view's draws, in object order (deterministic in the seed and the frame)
        jitter = rng.normal(0.0, 1.0, n_obj)
        swap = rng.random(n_obj) < fl.confusion
        u_pick, u_beta = rng.random(n_obj), rng.random(n_obj)
        vec = np.zeros((n_obj, E.shape[1]))
        En = E.numpy()
        for o in range(n_obj):
            model = self.recognition.object(int(obj_ins[o]), int(obj_cls[o]))
            true = En[model.true_class]
            if not model.candidates:
                vec[o] = true
                continue
            if swap[o]:  # a per-view error: another candidate, weighted like a hard object
                q = model.candidates[min(int(u_pick[o] * len(model.candidates)), len(model.candidates) - 1)]
                beta = 1.0 + 0.5 * u_beta[o]
            else:
                q = model.confusable
                beta = max(model.beta + fl.view_jitter * jitter[o], 0.0)
            vec[o] = true + beta * En[q]
        vec /= np.linalg.norm(vec, axis=1, keepdims=True).clip(min=1e-12)
        # masks: area-weighted mix of their objects
        hist = np.bincount(seg[v] * n_obj + obj[v], minlength=m * n_obj).reshape(m, n_obj).astype(np.float64)
        frac = hist / hist.sum(1, keepdims=True).clip(min=1)
        feats = frac @ vec
        feats /= np.linalg.norm(feats, axis=1, keepdims=True).clip(min=1e-12)
        # context: the dominant classes of the masks a mask touches, by contact length
        if fl.context_mix > 0 and m > 1:
            a = np.concatenate([seg[:, :-1].ravel(), seg[:-1].ravel()])
            b = np.concatenate([seg[:, 1:].ravel(), seg[1:].ravel()])
            t = (a != b) & (a >= 0) & (b >= 0)
            contact = np.bincount(np.concatenate([a[t] * m + b[t], b[t] * m + a[t]]), minlength=m * m)
            contact = contact.reshape(m, m).astype(np.float64)
            hist_mc = np.bincount(seg[v] * C + cls_idx[v], minlength=m * C).reshape(m, C)
            ctx = contact @ En[hist_mc.argmax(1)]
            n = np.linalg.norm(ctx, axis=1, keepdims=True)
            feats = feats + fl.context_mix * np.where(n > 0, ctx / n.clip(min=1e-12), 0.0)
        feats = torch.from_numpy(feats).float()
        feats = self._mix_parts(feats, seg, part, part_of_mask, m)
        return self._noisy(feats, m, rng)


def _factory(device: str = "cpu", scene_dir: str | None = None, faults: dict | Faults | None = None, seed: int = 0,
             feature_template: str = "{}", mode: str = "realistic", part_source: str = "auto") -> SimulatedPerception:
    if scene_dir is None:
        raise ConfigError("scene_dir", "missing: the simulated perception reads the scene's label images")
    if isinstance(faults, dict):
        faults = Faults.from_dict(faults)
    return SimulatedPerception(scene_dir, faults, seed, feature_template=feature_template, device=device, mode=mode,
                               part_source=part_source)


def register() -> None:
    """Register ``"simulated"`` with :func:`embodiedsplat.perception.register_backend` (idempotent).

    Called once by ``embodiedsplat.synthetic`` at import: the only place the name is registered."""
    register_backend("simulated", _factory)
