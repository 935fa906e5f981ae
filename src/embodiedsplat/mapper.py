"""OnlineMapper: runs each posed RGB-D frame through keyframing, perception, local Gaussians,
pairing, fusion and the semantic fields (Sec. 3-4, supp. A).

The mapper orchestrates; each stage lives in its own module and chooses its own backend
(``gaussians.local_gaussians``, ``fusion.pair_with_map``, ``fusion.fuse_pairs``, the fields of
``fields``; floater removal in ``floaters``). See docs/engine.md ("where things are").
"""

from __future__ import annotations

import inspect
import os
import threading
import time
from dataclasses import asdict, dataclass, field

import torch

from . import floaters, memory, semantics
from .backends import resolve_backend
from .config import RETIRED_SETTINGS, MapConfig
from .depth import AUTO, DepthSource, create_depth_source
from .errors import ConfigError, EmbeddingSpaceError, FrameError, StateError
from .fields import SparseField, make_fields, write_out
from .frame import Frame, Intrinsics, check_pose
from .fusion import BlockBounds, codebook_entries, fuse_pairs, fuse_pairs_and_caches, pairs_from_zbuffer, unpaired_in_morton_order, zbuffer
from .gaussians import GaussianStore, LocalGaussiansJob, any_valid_depth, count_valid_depth, grid_shape
from .keyframes import KeyframeSelector

FEATURES = ("2d", "3d", "ensemble")
"""What :meth:`OnlineMapper.query` / ``classify`` score with (``features=``)."""

STATE_VERSION = 1
"""Layout of :meth:`OnlineMapper.state_dict`. Version 1 states saved before the backend became a
runtime choice carry a retired setting in their config (``config.RETIRED_SETTINGS``); it is dropped on load."""


@dataclass
class FrameReport:
    """What :meth:`OnlineMapper.add_frame` did with one frame."""

    frame_index: int
    keyframe: bool
    pose_distance: float
    num_local: int = 0
    num_fused: int = 0
    num_appended: int = 0
    num_instances: int = 0
    num_gaussians: int = 0
    codebook_size: int = 0
    depth_source: str = ""
    """The depth source that gave this keyframe its depth ("" for skipped frames)."""
    reference_only: bool = False
    """A stereo keyframe with no usable reference yet: kept as a reference, no Gaussians added."""
    depth_coverage: float = 0.0
    """Fraction of the keyframe's pixels with (confident) depth from the depth source (filled holes not counted)."""
    depth_filled: float = 0.0
    """Fraction of the keyframe's pixels whose depth the perception filled (the ``conse`` worktop hole
    fill, off by default), with a lower confidence; 0 when nothing was filled."""
    note: str = ""
    """Why a keyframe added nothing (e.g. "reference only: ..."), "" otherwise."""
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def skipped(self) -> bool:
        return not self.keyframe

    def to_dict(self) -> dict:
        return asdict(self) | {"skipped": self.skipped}


@dataclass(frozen=True)
class GaussianView:
    """Read-only view of the map's Gaussians (tensors alias the map; do not write). See docs/engine-api.md."""

    means: torch.Tensor  # [M, 3] float32
    scales: torch.Tensor  # [M, 3] float32 std-devs
    quats: torch.Tensor  # [M, 4] float32 wxyz
    opacities: torch.Tensor  # [M] float32
    colors: torch.Tensor  # [M, 3] float32 RGB [0, 1]
    confidence: torch.Tensor  # [M] float32
    sem_idx: torch.Tensor  # [M, L-1] int32 (int16 / int32 in a quantised map)
    sem_w: torch.Tensor  # [M, L-1] float (max-scaled uint8 in a quantised map)
    codebook: torch.Tensor  # [K, D] float32 / float16, or a packed_codebook.PackedCodebook (codebook_dtype "intN")
    features: torch.Tensor | None = None  # [M, D] float32 (dense mode only)
    features_3d: torch.Tensor | None = None  # [M, D^s] float16 stored 3D features (full variant only)

    def __len__(self) -> int:
        return int(self.means.shape[0])


_GEOMETRY = {"means": (3,), "colors": (3,), "scales": (3,), "quats": (4,), "opacities": (), "confidence": ()}
"""The geometry fields of the map (float32); the semantics live in the fields."""


class OnlineMapper:
    """The online semantic Gaussian map. One writer (the caller of :meth:`add_frame`).

    Args:
        config: :class:`MapConfig` (defaults to ``MapConfig()``).
        perception: optional bundle with ``space``, ``dim``, ``process(frame) -> Frame`` and
            ``encode_text(list[str]) -> [Q, D]``; it runs on keyframes that arrive without
            ``instance_ids``.
        backend: compute backend of every ingest stage: "auto" (numba for CPU float32 data, torch
            otherwise), "numba" (CPU maps only) or "torch" (the reference). A runtime choice: it is
            not saved in the state, and a map continues with any backend.
        threads: 1, 2, or None ("auto"): with 2, a keyframe on a CPU map (numba) of >= 16,384 Gaussians
            runs work that does not depend on each other on a second thread: the map's z-buffer beside
            the local Gaussians, then half of the fusion and the keyframe's floater view and stereo
            references beside the other half. 1 keeps all of it on the calling thread. None: 2 for the
            keyframes that find a core idle (the 1-minute load average below the CPUs the process may
            use; on a busy machine a second thread only waits for a core), else 1. The map is the same
            bit for bit either way. A runtime choice, not saved.
    """

    def __init__(self, config: MapConfig | None = None, perception=None, backend: str = "auto",
                 threads: int | None = None):
        self.config = config or MapConfig()
        # a perception with per-map state (the conse structure prior) gives this map its own copy
        if perception is not None and hasattr(perception, "for_map"):
            perception = perception.for_map(self.config.gravity)
        self.perception = perception
        self.device = torch.device(self.config.device)
        resolve_backend(backend, self.device)  # ConfigError: an unknown name, or "numba" for a CUDA map
        self.backend = backend
        if threads is not None and (isinstance(threads, bool) or threads not in (1, 2)):
            raise ConfigError("threads", f"got {threads!r}, expected 1, 2 or None")
        self.threads = threads
        """1, 2 or None ("auto": 2 while a core is idle); see the class doc."""
        self._cpus = _usable_cpus()
        self.store = GaussianStore({name: (shape, torch.float32) for name, shape in _GEOMETRY.items()}, self.device)
        """The geometry (``means``, ``colors``, ``scales``, ``quats``, ``opacities``, ``confidence``)."""
        self._bounds = BlockBounds()   # block boxes of the centres: the pairing's frustum cull
        self.store.watch(self._bounds)
        self.codebook = semantics.Codebook(self.device, self.config.codebook_dtype)
        self.fields = make_fields(self.config, self.codebook, self.device, self.backend)
        """The semantic fields (``fields.FIELDS_BY_MODE``): the sparse field first, the last answers queries."""
        self.keyframes = KeyframeSelector(self.config.keyframe_distance, self.config.warmup_frames)
        self.views: list[floaters.KeyframeDepth] = []
        self.frames_received = 0
        self.num_keyframes = 0
        self.num_skipped = 0
        self.totals_ms: dict[str, float] = {}
        self.depth_sources: dict[str, DepthSource] = {}
        """The map's depth sources by name (``config.depth_source``; "auto": sensor and mvs)."""
        for name in (("sensor", "mvs") if self.config.depth_source == AUTO else (self.config.depth_source,)):
            self.depth_sources[name] = create_depth_source(name, self.config)  # ConfigError: unknown name
        self.revision = 0
        """Bumped whenever the map (Gaussians, caches, codebook) may have changed: a key for caches of
        derived data (e.g. the service's inverted entry index). Not saved in the state."""

    @property
    def sparse(self) -> SparseField:
        """The sparse coefficient field (every map has it)."""
        return self.fields[0]

    @property
    def field_2d(self):
        """The field that answers ``features="2d"`` (sparse, or dense in dense mode)."""
        return self.fields[-2] if self.config.variant == "full" else self.fields[-1]

    @property
    def field_3d(self):
        """The 3D feature field (full variant) or None."""
        return self.fields[-1] if self.config.variant == "full" else None

    def _features(self, features: str, what: str) -> str:
        if features not in FEATURES:
            raise ConfigError("features", f"got {features!r}, expected one of {', '.join(FEATURES)}")
        if features != "2d" and self.field_3d is None:
            raise ConfigError("features", f"{what} with features={features!r} needs MapConfig(variant='full')")
        return features

    # ------------------------------------------------------------------ ingest
    @property
    def embedding_space(self) -> str | None:
        return self.codebook.space

    @property
    def feature_dim(self) -> int | None:
        return self.codebook.dim

    def __len__(self) -> int:
        return len(self.store)

    def depth_source_for(self, frame: Frame) -> DepthSource:
        """The source that gives ``frame`` its depth: the configured one, or under "auto" the sensor for
        frames with depth and stereo for frames without."""
        if self.config.depth_source == AUTO:
            return self.depth_sources["sensor" if frame.has_depth else "mvs"]
        return self.depth_sources[self.config.depth_source]

    def _depth_range(self, frame: Frame) -> tuple[float, float]:
        """(near, far) metres of the map's Gaussians in view of ``frame`` (2nd / 98th percentile, with a
        margin), or ``config.mvs_depth_range`` while fewer than 100 of them are in view."""
        means = self.store["means"]
        cfg = self.config
        if len(means) >= 100:
            sample = means[:: max(1, len(means) // 8192)]
            T = torch.linalg.inv(frame.pose.double()).to(sample.device, torch.float32)
            p = sample @ T[:3, :3].T + T[:3, 3]
            z = p[:, 2]
            K = frame.intrinsics
            zs = z.clamp_min(1e-6)
            u, v = p[:, 0] / zs * K.fx + K.cx, p[:, 1] / zs * K.fy + K.cy
            seen = (z > cfg.depth_min) & (u > -0.5) & (u < frame.width - 0.5) & (v > -0.5) & (v < frame.height - 0.5)
            if int(seen.sum()) >= 100:
                q = torch.quantile(z[seen].float().cpu(), torch.tensor([0.02, 0.98]))
                near = max(float(q[0]) * 0.7, cfg.depth_min, 0.05)
                far = min(float(q[1]) * 1.4, cfg.depth_max)
                if far > near * 1.5:
                    return near, far
        return cfg.mvs_depth_range

    def _check_frame(self, frame: Frame) -> None:
        """Map-dependent checks; raise FrameError before any state changes."""
        if not isinstance(frame, Frame):
            raise FrameError("frame", f"got {type(frame).__name__}, expected embodiedsplat.Frame")
        source = self.depth_source_for(frame)
        if frame.depth is None and source.needs_depth:
            source.require_depth(frame)  # FrameError naming the source
        if frame.depth is not None and source.name in ("sensor", "supplied"):
            self._check_depth(frame)
        self._check_perception(frame)

    def _check_depth(self, frame: Frame) -> None:
        d = frame.depth
        if not any_valid_depth(d, self.config, self.backend):
            raise FrameError(
                "depth",
                f"no valid depth: all {d.numel()} values outside ({self.config.depth_min:g}, "
                f"{self.config.depth_max:g}) m (max seen {float(torch.nan_to_num(d, nan=0.0).max()):.4g})",
            )

    def _check_perception(self, frame: Frame) -> None:
        if frame.has_perception:
            D = frame.instance_features.shape[1]
            if self.codebook.dim is not None and D != self.codebook.dim:
                raise FrameError(
                    "instance_features", f"feature dimension {D} does not match the map's dimension {self.codebook.dim}"
                )
            space = frame.embedding_space
            if space is not None and self.codebook.space is not None and space != self.codebook.space:
                raise FrameError(
                    "embedding_space", f"got {space!r}, the map's codebook is in {self.codebook.space!r}"
                )
            for f in self.fields:
                if hasattr(f, "check_frame"):  # e.g. the full variant's checkpoint must fit the features
                    f.check_frame(frame)

    def _check_filled_depth(self, frame: Frame, sensed: torch.Tensor) -> None:
        """A perception that fills depth holes may add depth, never change a sensed pixel; and it must say
        how much it trusts the filled pixels (``depth_confidence``)."""
        if frame.depth.shape != sensed.shape or frame.depth_confidence is None:
            raise FrameError("depth", "the perception changed the depth without a depth confidence of the same shape")
        had = torch.isfinite(sensed) & (sensed > 0)
        if not torch.equal(frame.depth[had], sensed[had]):
            raise FrameError("depth", "the perception changed sensed depth values (a fill may only add depth to holes)")

    def add_frame(self, frame: Frame) -> FrameReport:
        """Integrate one frame. Raises :class:`FrameError` (map unchanged) on bad input."""
        t0 = time.perf_counter()
        timings: dict[str, float] = {}

        def lap(name: str, start: float) -> float:
            now = time.perf_counter()
            timings[name] = (now - start) * 1e3
            return now

        self._check_frame(frame)
        dist = self.keyframes.distance(frame.pose)
        is_key = self.keyframes.is_keyframe(frame.pose, dist)
        t = lap("validate", t0)
        report = FrameReport(self.frames_received, is_key, dist)
        if not is_key:
            self.keyframes.commit(frame.pose, False)
            self.frames_received += 1
            self.num_skipped += 1
            return self._finish(report, timings, t0)

        source = self.depth_source_for(frame)
        est = source.estimate(frame, self._depth_range(frame) if source.uses_references else None)
        t = lap("depth", t)
        report.depth_source = source.name
        observed = frame  # what the stereo references keep (the colour and pose as received)
        if est.reference_only:  # nothing to match against yet: the frame only becomes a reference
            self._observe(observed, est)
            self.keyframes.commit(frame.pose, True)
            self.frames_received += 1
            self.num_keyframes += 1
            report.reference_only, report.note = True, est.note
            return self._finish(report, timings, t0)
        if est.depth is not frame.depth or est.confidence is not frame.depth_confidence:
            frame = frame.with_depth(est.depth, est.confidence)  # (the sensor's depth is the frame's own)
        d = frame.depth
        report.depth_coverage = count_valid_depth(d, self.config, self.backend) / max(d.numel(), 1)
        if report.depth_coverage == 0.0:
            report.note = est.note or f"no confident depth from {source.name!r}: no Gaussians added"

        depth_confidence, filled = est.confidence, False
        if not frame.has_perception and self.perception is not None:
            frame = self.perception.process(frame)
            if frame.has_perception and frame.embedding_space is None:
                frame = frame.with_perception(frame.instance_ids, frame.instance_features, self.perception.space)
            self._check_perception(frame)
            filled = not _same_data(frame.depth, d)  # the perception filled depth holes (its confidence < 1 there)
            if filled:
                self._check_filled_depth(frame, d)
                depth_confidence = frame.depth_confidence
                report.depth_filled = (count_valid_depth(frame.depth, self.config, self.backend)
                                       - count_valid_depth(d, self.config, self.backend)) / max(d.numel(), 1)
            t = lap("perception", t)
        # the map's z-buffer in the frame's grid needs only the map and the pose: on the CPU (numba,
        # which releases the GIL) a second thread builds it, then helps with the local Gaussians
        job = LocalGaussiansJob(frame, self.config, self.device, self.backend, depth_confidence)
        zb = self._zbuffer_beside(frame, job)
        zb_beside = zb is not None
        try:
            job.work()
        finally:
            zb = zb.result() if zb_beside else None   # (joined on every path: it reads the map)
        local = job.result()
        t = lap("local", t)

        # --- all checks passed: from here on the map changes ---
        self.revision += 1
        # what the keyframe leaves besides the map (the floater view, the stereo references) reads only
        # the frame: beside the fusion, on the second thread, where the z-buffer was
        sensed = d if filled else None   # floater removal tests against sensed depth only (not filled holes)
        extras = (_Beside if zb_beside else _Inline)(self._keyframe_extras, frame, local, sensed, observed, est)
        try:
            appended, li = self._fuse_keyframe(frame, local, zb, report, timings, t, zb_beside)
        finally:
            view = extras.result()
        if view is not None:
            self.views.append(view)
        self.keyframes.commit(frame.pose, True)
        self.frames_received += 1
        self.num_keyframes += 1
        report.num_local = len(local)
        report.num_fused = int(li.numel())
        report.num_appended = appended
        return self._finish(report, timings, t0)

    def _keyframe_extras(self, frame: Frame, local, sensed, observed: Frame, est):
        """The keyframe's floater view (or None: ``keep_keyframe_depth`` off); the stereo sources observe it."""
        view = None
        if self.config.keep_keyframe_depth:
            view = floaters.keyframe_depth(frame, local, self.config.stride, sensed, self.config.depth_min)
        self._observe(observed, est)
        return view

    def _fuse_keyframe(self, frame: Frame, local, zb, report: FrameReport, timings: dict, t: float, split: bool):
        """Codebook, pairing, fusion and append of a checked keyframe: (Gaussians appended, the pairs' local
        ids). ``split``: the fusion may run on two threads (numba on the CPU)."""

        def lap(name: str, start: float) -> float:
            now = time.perf_counter()
            timings[name] = (now - start) * 1e3
            return now

        entry = torch.full((len(local),), -1, dtype=torch.int64, device=self.device)  # codebook id per local
        if frame.has_perception:
            ids = self.codebook.append(frame.instance_features, frame.embedding_space)
            report.num_instances = int(ids.shape[0])
            if ids.numel():
                entry = codebook_entries(local.instance, ids, self.backend)

        if zb is None and len(local) and len(self.store):
            zb = zbuffer(self.store["means"], frame.pose, frame.intrinsics, local.grid, self.config.stride,
                         self.backend, self._bounds)
        li, gi = pairs_from_zbuffer(self.store["means"], local, zb, self.config, self.backend)
        t = lap("pairing", t)
        prepared = False
        for f in self.fields:
            if hasattr(f, "prepare"):  # the full variant's networks, on the previous map (memory) and the keyframe
                f.prepare(local, entry, li, gi, self.store["means"], frame.pose)
                prepared = True
        if prepared:
            t = lap("features_3d", t)
        P = int(li.numel())
        if P >= _SPLIT_MIN_PAIRS and split and all(type(f) is SparseField for f in self.fields):
            # two threads, each on half of the pairs: every map row is in one pair at most, so the halves
            # write disjoint rows (the numba kernels release the GIL); the rows are announced first, here
            for f in self.fields:
                f.announce(gi)
            self.store.will_write(gi)
            h = P // 2
            other = _Beside(self._fuse_rows, local, entry, li[:h], gi[:h], True)
            try:
                self._fuse_rows(local, entry, li[h:], gi[h:], True)
            finally:
                other.result()
        elif P:
            self._fuse_rows(local, entry, li, gi, False)
        t = lap("fusion", t)
        appended = self._append(local, li, entry, split)
        lap("append", t)
        return appended, li

    def _fuse_rows(self, local, entry: torch.Tensor, li: torch.Tensor, gi: torch.Tensor, announced: bool) -> None:
        """Fuse the pairs (``li``, ``gi`` [P] int64) into the fields and the geometry; ``announced``: the rows
        were announced already (``SparseField.announce``, ``GaussianStore.will_write``)."""
        sparse = self.fields[0] if len(self.fields) == 1 and type(self.fields[0]) is SparseField else None
        if sparse is not None and not sparse.quantized and self.backend != "torch":   # one numba pass for both
            if not announced:
                sparse.announce(gi)
                self.store.will_write(gi)
                announced = True
            if fuse_pairs_and_caches(self.store, local, li, gi, entry, sparse.sem_idx, sparse.sem_w, self.backend):
                return
        # the fields fuse with the confidences before eq. 2b changes them (Algorithm 1)
        # (index_select: the [P] gathers at half the cost of advanced indexing on CPU)
        wl, wg = local.confidence.index_select(0, li), self.store["confidence"].index_select(0, gi)
        pair_entry = entry.index_select(0, li)
        for f in self.fields:
            if announced:
                f.fuse_rows(gi, pair_entry, wl, wg)
            else:
                f.fuse_pairs(gi, pair_entry, wl, wg)
        if not announced:
            self.store.will_write(gi)   # a deferred copy (state_dict(copy=False)) keeps the rows' old values
        fuse_pairs(self.store, local, li, gi, self.backend)

    def _two_threads(self) -> bool:
        """Whether this keyframe may use a second thread (``threads``)."""
        if self.threads is not None:
            return self.threads == 2
        if self._cpus < 2:
            return False
        try:
            return os.getloadavg()[0] < self._cpus
        except (AttributeError, OSError):   # no load average on this OS: assume the machine is not busy
            return True

    def _zbuffer_beside(self, frame: Frame, job: LocalGaussiansJob):
        """A :class:`_Beside` building :func:`fusion.zbuffer` of the map in ``frame``'s grid, then working on
        ``job``, where the z-buffer is the numba kernel on a map of at least ``_BESIDE_MIN_ROWS`` rows and
        ``threads`` is 2; else None (the z-buffer is built after the local Gaussians, on this thread)."""
        means = self.store["means"]
        if not self._two_threads() or len(self.store) < _BESIDE_MIN_ROWS or resolve_backend(self.backend, means.device,
                                                                 means.dtype == torch.float32) != "numba":
            return None
        grid = grid_shape(frame.height, frame.width, self.config.stride)

        def beside():
            zb = zbuffer(means, frame.pose, frame.intrinsics, grid, self.config.stride, self.backend, self._bounds)
            job.work()
            return zb

        return _Beside(beside)

    # -- the keyframe test on a pose alone (a service decodes only the frames that need it) --
    def keyframe_due(self, pose: torch.Tensor) -> bool:
        """Whether a frame at ``pose`` (a [4, 4] camera-to-world pose, validated as by
        :func:`embodiedsplat.frame.check_pose`) would be a keyframe now: the test :meth:`add_frame` runs
        first. A frame for which it is False leaves the map as it is; :meth:`skip_frame` counts it
        without its images."""
        return self.keyframes.is_keyframe(pose)

    def skip_frame(self, pose: torch.Tensor) -> FrameReport:
        """Count a frame that the keyframe test skips from its pose alone: what :meth:`add_frame` does
        with such a frame, without the images (the map, the keyframe test's state and the counters end
        up the same; only the depth check of the images does not run).

        Raises:
            FrameError: ``pose`` is not a valid rigid pose (:func:`embodiedsplat.frame.check_pose`).
            StateError: ``pose`` is due as a keyframe (:meth:`keyframe_due`): it needs :meth:`add_frame`.
        """
        t0 = time.perf_counter()
        pose = check_pose(pose)
        dist = self.keyframes.distance(pose)
        if self.keyframes.is_keyframe(pose, dist):
            raise StateError(f"a frame at this pose is a keyframe (distance {dist:.4g} to the last one): "
                             "add it with add_frame")
        report = FrameReport(self.frames_received, False, dist)
        self.keyframes.commit(pose, False)
        self.frames_received += 1
        self.num_skipped += 1
        return self._finish(report, {"validate": (time.perf_counter() - t0) * 1e3}, t0)

    def keyframe_predictor(self) -> KeyframeSelector:
        """A copy of the keyframe test's state: a service runs it ahead over the frames it has queued, to
        decode in advance only those that will be keyframes (a guess: :meth:`keyframe_due` decides)."""
        sel = KeyframeSelector(self.config.keyframe_distance, self.config.warmup_frames)
        sel.load_state_dict({k: (v.clone() if isinstance(v, torch.Tensor) else v)
                             for k, v in self.keyframes.state_dict().items()})
        return sel
    def _observe(self, frame: Frame, est) -> None:
        """Every stereo source keeps the applied keyframe as a reference (under "auto", sensor keyframes
        too: a stream may lose its depth part-way)."""
        for src in self.depth_sources.values():
            if src.uses_references:
                src.observe(frame, est)

    def _finish(self, report: FrameReport, timings: dict, t0: float) -> FrameReport:
        timings["total"] = (time.perf_counter() - t0) * 1e3
        prefix = "keyframe." if report.keyframe else "skipped."
        for k, v in timings.items():
            self.totals_ms[prefix + k] = self.totals_ms.get(prefix + k, 0.0) + v
        report.timings_ms = timings
        report.num_gaussians = len(self.store)
        report.codebook_size = len(self.codebook)
        return report

    def _append(self, local, li: torch.Tensor, entry: torch.Tensor, split: bool = False) -> int:
        """Append the local Gaussians that found no partner (in Morton order of their cells: the frustum
        cull's blocks, ``fusion.BlockBounds``, stay compact); returns how many. ``split``: the sparse
        caches (a store of their own) are appended on a second thread beside the geometry."""
        new = unpaired_in_morton_order(local, li, self.backend)
        n = int(new.numel())
        if n == 0:
            return 0

        def fields():
            entry_new, conf_new = entry.index_select(0, new), local.confidence.index_select(0, new)
            for f in self.fields:
                f.append(entry_new, conf_new)

        other = _Beside(fields) if split and all(type(f) is SparseField for f in self.fields) else None
        try:
            self.store.append_rows({name: getattr(local, name) for name in _GEOMETRY}, new)   # gathered in place
        finally:
            if other is not None:
                other.result()
        if other is None:
            fields()
        return n

    # ------------------------------------------------------------------ queries
    def gaussians(self) -> GaussianView:
        st = self.store
        extra = {}
        for f in self.fields:
            extra.update(f.view())
        return GaussianView(
            st["means"], st["scales"], st["quats"], st["opacities"], st["colors"], st["confidence"], **extra
        )

    def _require_semantics(self, what: str) -> None:
        if self.codebook.dim is None:
            raise EmbeddingSpaceError(f"{what}: the map has no semantic features yet (no frame carried perception)")

    def query(self, text_embeddings: torch.Tensor, out: torch.Tensor | None = None,
              smooth: bool | None = None, features: str = "2d", tau: float | None = None) -> torch.Tensor:
        """Per-Gaussian cosine similarity with unit text embeddings [Q, D] (or [D]) -> [M, Q] (or [M]).

        ``features="2d"``: sparse mode: the codebook-based similarity (eq. 7-8); dense mode: the cosine
        with each Gaussian's fused feature (eq. 3); Gaussians without semantics score 0. Full variant
        only: ``"3d"``: the cosine with D_sem(g_hat); ``"ensemble"``: tau * max + (1 - tau) * min of the
        two cosines (``config.ensemble_tau``; the 2D score of a Gaussian without 2D semantics is 0, as in
        ``"2d"``).
        ``out``: an optional float32 tensor of the result's shape on the map's device, written and
        returned (a caller that queries often reuses it instead of a fresh [M, Q] allocation;
        SparseFieldError if its shape or dtype is wrong). ``smooth`` (None: ``config.smoothing ==
        "superpoints"``): scores averaged over superpoints (:meth:`regions`).
        """
        self._require_semantics("query")
        features = self._features(features, "query")
        if features == "2d":
            if out is None:  # a field written before ``out`` existed takes the text only
                scores = self.field_2d.query(text_embeddings)
            else:
                scores = self.field_2d.query(text_embeddings, out=out)
        else:
            scores = self._query_3d(text_embeddings, features, tau)
            if out is not None:
                scores = write_out(scores, out)
        if not self._smooth(smooth):
            return scores
        smoothed = self._smoothed(scores)
        return smoothed if out is None else out.copy_(smoothed)

    def _query_3d(self, text_embeddings: torch.Tensor, features: str, tau: float | None) -> torch.Tensor:
        s3 = self.field_3d.query(text_embeddings)
        if features == "3d":
            return s3
        s2 = self.field_2d.query(text_embeddings)
        tau = self._tau(tau)
        return tau * torch.maximum(s2, s3) + (1 - tau) * torch.minimum(s2, s3)

    def _tau(self, tau: float | None) -> float:
        if tau is None:
            return self.config.ensemble_tau
        if not (isinstance(tau, (int, float)) and 0.5 <= tau <= 1):
            raise ConfigError("tau", f"got {tau!r}, expected a number in [0.5, 1]")
        return float(tau)

    def classify(self, class_embeddings: torch.Tensor, return_probs: bool = False, temperature: float | None = None,
                 smooth: bool | None = None, features: str = "2d", tau: float | None = None):
        """Class probabilities over C class prompts [C, D] (see :func:`semantics.classify`).

        ``features``: "2d" (P^2D), or on the full variant "3d" (P^3D = softmax(temperature * cos(t,
        D_sem(g_hat)))) or "ensemble" (P = max(P2D, P3D)^tau * min(P2D, P3D)^(1 - tau), Sec. 4.2, on
        every Gaussian: one without 2D semantics has P2D = 0, as in "2d", so for tau < 1 it abstains
        there too). ``tau``: the ensemble's exponent (default ``config.ensemble_tau``).

        Returns probs [M, C] if ``return_probs`` else (labels [M] int64 (-1 = no semantics), confidence [M]).
        ``smooth`` (None: ``config.smoothing == "superpoints"``): the probabilities of each Gaussian are
        the confidence-weighted mean over its superpoint (:meth:`regions`), so a surface is not speckled;
        Gaussians without semantics stay -1.
        """
        self._require_semantics("classify")
        features = self._features(features, "classify")
        temp = self.config.classify_temperature if temperature is None else float(temperature)
        smooth = self._smooth(smooth)
        if features == "2d" and not smooth:
            return self.field_2d.classify(class_embeddings, temp, return_probs)
        probs = self._class_probs(class_embeddings, temp, features, tau)
        if smooth:
            probs = self._smoothed(probs)
        if return_probs:
            return probs
        conf, labels = probs.max(1)
        live = probs.sum(1) > 0
        return torch.where(live, labels, -1), conf

    def _class_probs(self, class_embeddings: torch.Tensor, temp: float, features: str,
                     tau: float | None) -> torch.Tensor:
        """[M, C] class probabilities of ``features`` ("2d", "3d" or "ensemble")."""
        if features == "2d":
            return self.field_2d.classify(class_embeddings, temp, True)
        p3 = self.field_3d.classify(class_embeddings, temp, True)
        if features == "ensemble":
            p2 = self.field_2d.classify(class_embeddings, temp, True)
            tau = self._tau(tau)
            # the paper's eq. as it stands: where P2D = 0 (no 2D semantics) min = 0, so P = 0 for tau < 1
            # (the Gaussian abstains, as in "2d"; answering with P3D there cost 3-4 mIoU on tuning seeds)
            return torch.maximum(p2, p3).pow(tau) * torch.minimum(p2, p3).pow(1 - tau)
        return p3

    def regions(self) -> torch.Tensor:
        """Superpoint id [M] int64 per Gaussian (:func:`embodiedsplat.regions.superpoints` over the
        centres, thinnest-axis normals and colours, voxel ``config.region_voxel``); cached per revision."""
        from .regions import gaussian_normals, superpoints

        cached = getattr(self, "_regions", None)
        if cached is not None and cached[0] == self.revision:
            return cached[1]
        st = self.store
        ids = superpoints(st["means"], gaussian_normals(st["scales"], st["quats"]), st["colors"],
                          voxel=self.config.region_voxel)
        self._regions = (self.revision, ids)
        return ids

    def _smooth(self, smooth: bool | None) -> bool:
        return self.config.smoothing == "superpoints" if smooth is None else bool(smooth)

    def _smoothed(self, values: torch.Tensor) -> torch.Tensor:
        """[M, C] (or [M]) rows -> their confidence-weighted superpoint means; rows of Gaussians without
        semantics neither vote nor change."""
        from .regions import smooth_over_regions

        live = (self.sparse.sem_w > 0).any(1)
        w = self.store["confidence"] * live
        out = smooth_over_regions(values, self.regions(), w)
        return torch.where(live if out.ndim == 1 else live[:, None], out, values.float())

    # -- search (self-contained: reads only gaussians(), query(), revision, config.semantic_mode) --
    def top_k(self, embeddings: torch.Tensor, k: int, *, boxes: int = 0, use_index: bool = True, features: str = "2d"):
        """The ``k`` best-scoring Gaussians per query embedding, exact, with optional region boxes.

        The same answer as ranking every Gaussian's :meth:`query` score (score descending, then
        Gaussian id ascending: the explicit tie rule), without a full sort: on CPU in sparse mode a
        sampled threshold, the fused score-and-threshold kernel and, from the second search of an
        unchanged map on, an inverted entry index prune the pass (see :mod:`embodiedsplat.search`).
        Derived data (float32 codebook, entry index) is cached per :attr:`revision` and rebuilt only
        after the map changed. A lone query is scored as a batch of two identical rows, so its scores
        are those of ``query`` on a batch of >= 2 queries, whatever it is searched with.

        Args:
            embeddings: [Q, D] (or [D]: one query) float text / query embeddings, finite, D = the
                map's feature dimension; normalised here. 1 <= Q <= 4096.
            k: Gaussians per query, >= 0 (more than the map holds gives all of them).
            boxes: boxes of the best-matching regions per query (0 = none; see
                :func:`embodiedsplat.search.boxes_of_points`).
            use_index: allow the entry index (the answer is the same without it).
            features: "2d", or on the full variant "3d" / "ensemble": the scores of :meth:`query`
                with those features, ranked by the same rule (no entry index: every row is scored).

        Returns:
            :class:`embodiedsplat.search.TopK` with ``rows`` [Q, k'] int64 Gaussian ids (k' =
            min(k, M)), ``scores`` [Q, k'] float32, ``xyz`` [Q, k', 3] float32 centres, ``n_pos`` [Q]
            int64 positive scores (estimated from a row sample on maps of >= 32768 Gaussians),
            ``boxes`` [Q] lists of dicts (min, max, center, score, count), ``num_gaussians``,
            ``rows_scored``, ``timings_ms``.

        Raises:
            SearchError: malformed ``embeddings`` / ``k`` / ``boxes``.
            EmbeddingSpaceError: the map has no semantics yet, or D is not the map's dimension.

        Not thread-safe: call it where :meth:`add_frame` cannot run at the same time.

        Example:
            >>> import torch
            >>> from embodiedsplat import Frame, Intrinsics, OnlineMapper
            >>> ids = torch.zeros(32, 32, dtype=torch.int64); ids[:, 16:] = 1   # two instances
            >>> frame = Frame(torch.full((32, 32, 3), 128, dtype=torch.uint8), torch.full((32, 32), 2.0),
            ...               Intrinsics(30.0, 30.0, 16.0, 16.0), torch.eye(4, dtype=torch.float64),
            ...               instance_ids=ids, instance_features=torch.eye(2, 8))
            >>> mapper = OnlineMapper()
            >>> _ = mapper.add_frame(frame)
            >>> hit = mapper.top_k(torch.eye(8)[1], k=3)                # the instance on the right
            >>> hit.rows.shape, bool((hit.xyz[0, :, 0] > 0).all()), hit.scores[0].tolist()
            (torch.Size([1, 3]), True, [1.0, 1.0, 1.0])
        """
        from .search import SearchCache, search

        cache = getattr(self, "_search_cache", None)  # created here so that __init__ need not know
        if cache is None:
            cache = self._search_cache = SearchCache()
        if self._features(features, "top_k") != "2d":
            return search(self.gaussians(), embeddings, k, query=lambda e: self.query(e, features=features),
                          boxes=boxes, use_index=False, dense=True)
        # a map without semantics has no codebook: search falls back to query(), which says so
        return search(self.gaussians(), embeddings, k, revision=self.revision, cache=cache, query=self.query,
                      boxes=boxes, use_index=use_index, dense=self.config.semantic_mode == "dense")

    def search_cache_bytes(self) -> int:
        """Memory of the data :meth:`top_k` derived from the current map (entry index, codebook copy)."""
        cache = getattr(self, "_search_cache", None)
        return 0 if cache is None else cache.nbytes

    def resident_bytes(self) -> int:
        """Bytes the map really holds: the buffers of the geometry and of every field at their capacity
        (x1.5 growth slack), the codebook's buffer, the keyframe depth grids of floater removal and
        :meth:`search_cache_bytes`. ``stats()["memory"]`` counts live rows only (a map restored from its
        state holds no growth slack, so this differs where the stats agree); this is what a memory cap
        should compare."""
        fields = sum(f.held_nbytes() if hasattr(f, "held_nbytes") else f.nbytes() for f in self.fields)
        views = sum(v.depth.numel() * v.depth.element_size() for v in self.views)
        return self.store.held_nbytes() + fields + self.codebook.held_nbytes() + views + self.search_cache_bytes()

    # ------------------------------------------------------------------ refinement
    def remove_floaters(self) -> int:
        """FreeSplat++-style weighted floater removal (supp. A.2 "Post Refinement"; :mod:`floaters`).

        For every kept keyframe view, a Gaussian that projects onto a pixel with valid depth D and
        sits more than ``max(floater_margin_ratio * D, floater_margin_min)`` in front of it is a
        floater in that view. Opacity is scaled by ``1 - floaters / views that see it``; semantics
        are kept. Returns the number of Gaussians whose opacity was lowered.
        """
        if len(self.store) == 0 or not self.views:
            return 0
        self.revision += 1
        self.store.will_write(None)   # every row's opacity may change in place (a deferred copy saves all)
        return floaters.remove_floaters(self.store["means"], self.store["opacities"], self.views, self.config)

    # ------------------------------------------------------------------ stats & state
    def stats(self) -> dict:
        """Counters, memory (``memory.memory_report``) and mean stage timings of the map."""
        M, K = len(self.store), len(self.codebook)
        sparse = self.sparse
        mem = memory.memory_report(
            M, self.config.cache_length, sparse.sem_idx.dtype, sparse.sem_w.dtype, K, self.codebook.dim or 0,
            self.codebook.dtype_name, geometry_bytes=self.store.nbytes(),
            feature_field_bytes=sum(f.nbytes() for f in self.fields[1:] if f is not self.field_3d),
            scale_bytes=None if sparse.sem_scale is None else sparse.sem_scale.numel() * sparse.sem_scale.element_size(),
        )
        if self.field_3d is not None:  # the full variant's [M, 64] float16 3D features
            mem["field_3d_bytes"] = self.field_3d.nbytes()
            mem["semantic_bytes"] += mem["field_3d_bytes"]
            mem["compression_ratio"] = mem["dense_equivalent_bytes"] / mem["semantic_bytes"] if mem["dense_equivalent_bytes"] else 0.0
        return {
            "frames_received": self.frames_received,
            "keyframes": self.num_keyframes,
            "skipped": self.num_skipped,
            "num_gaussians": M,
            "codebook_size": K,
            "feature_dim": self.codebook.dim,
            "embedding_space": self.codebook.space,
            "semantic_mode": self.config.semantic_mode,
            "variant": self.config.variant,
            "memory": mem,
            # mean milliseconds per stage: "keyframe.<stage>" over keyframes, "skipped.<stage>" over skipped frames
            "mean_ms": {
                k: v / max(self.num_keyframes if k.startswith("keyframe.") else self.num_skipped, 1)
                for k, v in self.totals_ms.items()
            },
        }

    def state_dict(self, copy: bool = True) -> dict:
        """Everything needed to restore the map exactly (CPU tensors + plain Python values). Every tensor
        is a copy: the result stays valid while the map goes on changing (nothing else needs cloning).

        ``copy=False`` (a snapshot that does not stop ingest): the per-Gaussian tensors (``store`` and the
        feature fields: nearly all the bytes) are :class:`~embodiedsplat.gaussians.DeferredRows` instead,
        copied later by :func:`~embodiedsplat.gaussians.copy_deferred` (from another thread too, while
        :meth:`add_frame` goes on) exactly as they are at this call: until then every in-place update of a
        row saves its old value first (copy-on-write; appended rows need nothing). The rest is copied now
        (small), except the kept views' depths and the codebook's rows, which the map never changes in
        place: those are shared (a caller that changes them copies them first). Call it where :meth:`add_frame` cannot run at the
        same time; copy or release (:func:`~embodiedsplat.gaussians.release_deferred`) the result, else
        the map keeps saving rows.

        Layout (STATE_VERSION 1): ``store`` holds the geometry and the sparse caches (``sem_idx``,
        ``sem_w``), each other field its own key (``dense``: the dense features or None).
        """
        state = {
            "version": STATE_VERSION,
            "config": self.config.to_dict(),
            "store": self.store.state_dict(copy),
            "codebook": self.codebook.state_dict(copy),   # append-only rows: a view stays exact
            "keyframes": self.keyframes.state_dict(),
            # a kept view is never changed in place: copy=False hands out its depth as it is
            "views": [
                {"depth": v.depth.cpu().clone() if copy else v.depth.cpu(), "pose": v.pose.clone(),
                 "intrinsics": asdict(v.intrinsics)}
                for v in self.views
            ],
            "depth_sources": {name: src.state_dict() for name, src in self.depth_sources.items()},
            "counters": {
                "frames_received": self.frames_received,
                "keyframes": self.num_keyframes,
                "skipped": self.num_skipped,
                "totals_ms": dict(self.totals_ms),
            },
        }
        state.setdefault("dense", None)
        for f in self.fields:
            if f.state_key == "store":
                state["store"].update(_field_state(f, copy))
            else:
                state[f.state_key] = _field_state(f, copy)
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore from :meth:`state_dict` (the config in the state must match this mapper's, except
        device; settings that left the config, ``config.RETIRED_SETTINGS``, are ignored)."""
        self.revision += 1
        try:
            if state.get("version") != STATE_VERSION:
                raise StateError(f"state version {state.get('version')!r}, expected {STATE_VERSION}")
            # settings added since the state was saved take their defaults (the behaviour it was made with)
            theirs = MapConfig().to_dict() | {k: v for k, v in state["config"].items() if k not in RETIRED_SETTINGS}
            theirs["device"] = self.config.device
            ours = self.config.to_dict()
            if theirs != ours:
                diff = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
                raise StateError(f"state was saved with other settings: {', '.join(diff)}")
            store = state["store"]
            self.store.load_state_dict({name: store[name] for name in _GEOMETRY})
            self.codebook.load_state_dict(state["codebook"])
            for f in self.fields:
                f.load_state_dict(store if f.state_key == "store" else state.get(f.state_key), len(self.store))
            self.keyframes.load_state_dict(state["keyframes"])
            self.views = [
                floaters.KeyframeDepth(v["depth"].to(self.device), v["pose"].clone(), Intrinsics(**v["intrinsics"]))
                for v in state["views"]
            ]
            for name, src in self.depth_sources.items():  # absent in states saved before depth sources
                src.load_state_dict(state.get("depth_sources", {}).get(name, {}))
            c = state["counters"]
            self.frames_received, self.num_keyframes, self.num_skipped = c["frames_received"], c["keyframes"], c["skipped"]
            self.totals_ms = dict(c["totals_ms"])
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, StateError):
                raise
            raise StateError(f"cannot load state: {exc}") from exc

    @classmethod
    def from_state_dict(
        cls, state: dict, device: str | None = None, perception=None, backend: str = "auto", threads: int | None = None
    ) -> OnlineMapper:
        """A mapper restored from :meth:`state_dict`, optionally on another device / with another backend
        (``threads``: as in the constructor)."""
        try:
            config = MapConfig.from_dict(state["config"])
        except (KeyError, TypeError) as exc:
            raise StateError(f"cannot load state: {exc}") from exc
        if device is not None:
            config = config.replace(device=device)
        mapper = cls(config, perception, backend, threads)
        mapper.load_state_dict(state)
        return mapper


def _usable_cpus() -> int:
    """CPUs this process may run on (its affinity where the OS tells it)."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)


_BESIDE_MIN_ROWS = 16384
"""Map rows from which :meth:`OnlineMapper.add_frame` builds the z-buffer on a second thread (below,
the ~0.1 ms of a thread start is more than the z-buffer)."""


_SPLIT_MIN_PAIRS = 8192
"""Pairs from which the fusion of a keyframe runs on two threads (:meth:`OnlineMapper._fuse_keyframe`)."""


class _Beside:
    """``fn(*args)`` on a second thread (for numba kernels, which release the GIL); :meth:`result` joins
    it and returns its value or raises its exception. One thread per call: nothing outlives the call."""

    def __init__(self, fn, *args):
        self._value, self._error = None, None
        self._thread = threading.Thread(target=self._run, args=(fn, args), daemon=True)
        self._thread.start()

    def _run(self, fn, args) -> None:
        try:
            self._value = fn(*args)
        except BaseException as e:  # noqa: BLE001 - re-raised on the calling thread by result()
            self._error = e

    def result(self):
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value


class _Inline:
    """:class:`_Beside`'s interface, run at once on this thread."""

    def __init__(self, fn, *args):
        self._value = fn(*args)

    def result(self):
        return self._value


def _same_data(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Whether two tensors view the same data (a Frame re-wraps its tensors, so ``is`` cannot tell)."""
    return a is b or (a.data_ptr() == b.data_ptr() and a.shape == b.shape and a.stride() == b.stride()
                      and a.dtype == b.dtype)


def _field_state(field, copy: bool):
    """``field.state_dict()``; deferred copies (``copy=False``) only from a field whose ``state_dict`` takes
    ``copy`` (a field written before that flag existed gives its copies, which is always safe)."""
    if copy:
        return field.state_dict()
    try:
        takes = "copy" in inspect.signature(field.state_dict).parameters
    except (TypeError, ValueError):
        takes = False
    return field.state_dict(copy=False) if takes else field.state_dict()
