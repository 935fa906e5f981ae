"""OnlineMapper: runs each posed RGB-D frame through keyframing, perception, local Gaussians,
pairing, fusion and the sparse coefficient field (Sec. 3-4, supp. A)."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import torch

from . import cpu_kernels, semantics
from .config import MapConfig
from .errors import EmbeddingSpaceError, FrameError, StateError
from .frame import Frame, Intrinsics
from .fusion import broader_fusion_pairs, fuse_quaternions, nearest_per_cell, project_to_grid, weighted_mean
from .gaussians import GaussianStore, LocalGaussians, local_gaussians
from .keyframes import KeyframeSelector

STATE_VERSION = 1
_GEOMETRY = ("means", "colors", "scales", "quats", "opacities", "confidence")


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
    sem_idx: torch.Tensor  # [M, L-1] int32
    sem_w: torch.Tensor  # [M, L-1] float
    codebook: torch.Tensor  # [K, D]
    features: torch.Tensor | None = None  # [M, D] float32 (dense mode only)

    def __len__(self) -> int:
        return int(self.means.shape[0])


@dataclass
class _View:
    """A keyframe kept for floater removal: strided depth, pose, grid intrinsics."""

    depth: torch.Tensor  # [h, w] float16 metres
    pose: torch.Tensor  # [4, 4] float64
    intrinsics: Intrinsics


class OnlineMapper:
    """The online semantic Gaussian map. One writer (the caller of :meth:`add_frame`).

    Args:
        config: :class:`MapConfig` (defaults to ``MapConfig()``).
        perception: optional bundle with ``space``, ``dim``, ``process(frame) -> Frame`` and
            ``encode_text(list[str]) -> [Q, D]``; it runs on keyframes that arrive without
            ``instance_ids``.
    """

    def __init__(self, config: MapConfig | None = None, perception=None):
        self.config = config or MapConfig()
        self.perception = perception
        self.device = torch.device(self.config.device)
        S = self.config.cache_length - 1
        wdtype = semantics._DTYPES[self.config.semantic_weight_dtype]
        self.store = GaussianStore(
            {
                "means": ((3,), torch.float32),
                "colors": ((3,), torch.float32),
                "scales": ((3,), torch.float32),
                "quats": ((4,), torch.float32),
                "opacities": ((), torch.float32),
                "confidence": ((), torch.float32),
                "sem_idx": ((S,), torch.int32),
                "sem_w": ((S,), wdtype),
            },
            self.device,
        )
        self.codebook = semantics.Codebook(self.device, self.config.codebook_dtype)
        self.dense: GaussianStore | None = None  # [M, D] features in semantic_mode="dense"
        self.keyframes = KeyframeSelector(self.config.keyframe_distance, self.config.warmup_frames)
        self.views: list[_View] = []
        self._cpu_kernels = self.config.cpu_kernels and self.device.type == "cpu"
        self.frames_received = 0
        self.num_keyframes = 0
        self.num_skipped = 0
        self.totals_ms: dict[str, float] = {}
        self.revision = 0
        """Bumped whenever the map (Gaussians, caches, codebook) may have changed: a key for caches of
        derived data (e.g. the service's inverted entry index). Not saved in the state."""

    # ------------------------------------------------------------------ ingest
    @property
    def embedding_space(self) -> str | None:
        return self.codebook.space

    @property
    def feature_dim(self) -> int | None:
        return self.codebook.dim

    def __len__(self) -> int:
        return len(self.store)

    def _check_frame(self, frame: Frame) -> None:
        """Map-dependent checks; raise FrameError before any state changes."""
        if not isinstance(frame, Frame):
            raise FrameError("frame", f"got {type(frame).__name__}, expected embodiedsplat.Frame")
        d = frame.depth
        valid = torch.isfinite(d) & (d > self.config.depth_min) & (d < self.config.depth_max)
        if not bool(valid.any()):
            raise FrameError(
                "depth",
                f"no valid depth: all {d.numel()} values outside ({self.config.depth_min:g}, "
                f"{self.config.depth_max:g}) m (max seen {float(torch.nan_to_num(d, nan=0.0).max()):.4g})",
            )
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
        is_key = self.keyframes.is_keyframe(frame.pose)
        t = lap("validate", t0)
        report = FrameReport(self.frames_received, is_key, dist)
        if not is_key:
            self.keyframes.commit(frame.pose, False)
            self.frames_received += 1
            self.num_skipped += 1
            return self._finish(report, timings, t0)

        if not frame.has_perception and self.perception is not None:
            frame = self.perception.process(frame)
            if frame.has_perception and frame.embedding_space is None:
                frame = frame.with_perception(frame.instance_ids, frame.instance_features, self.perception.space)
            self._check_frame(frame)
            t = lap("perception", t)
        if self._cpu_kernels:
            local = cpu_kernels.local_gaussians_cpu(frame, self.config)
        else:
            local = local_gaussians(frame, self.config, self.device)
        t = lap("local", t)

        # --- all checks passed: from here on the map changes ---
        self.revision += 1
        l_idx = torch.full((len(local),), -1, dtype=torch.int64, device=self.device)
        feats = None
        if frame.has_perception:
            ids = self.codebook.append(frame.instance_features, frame.embedding_space)
            report.num_instances = int(ids.shape[0])
            inst = local.instance
            if ids.numel():
                l_idx = torch.where(inst >= 0, ids[inst.clamp_min(0)], l_idx)
            if self.config.semantic_mode == "dense":
                feats = self.codebook.features.float()[l_idx.clamp_min(0)] * (l_idx >= 0)[:, None]
                self._ensure_dense()

        pair_local, pair_global = self._pairs(frame, local)
        t = lap("pairing", t)
        self._fuse(local, pair_local, pair_global, l_idx, feats)
        t = lap("fusion", t)
        appended = self._append(local, pair_local, l_idx, feats)
        t = lap("append", t)

        if self.config.keep_keyframe_depth:
            h, w = local.grid
            grid_depth = torch.zeros(h * w, dtype=torch.float16, device=self.device)
            grid_depth[local.cell] = local.depth.to(torch.float16)
            s = self.config.stride
            K = frame.intrinsics
            off = s // 2
            self.views.append(
                _View(grid_depth.reshape(h, w), frame.pose.clone(), Intrinsics(K.fx / s, K.fy / s, (K.cx - off) / s, (K.cy - off) / s))
            )
        self.keyframes.commit(frame.pose, True)
        self.frames_received += 1
        self.num_keyframes += 1
        report.num_local = len(local)
        report.num_fused = int(pair_local.numel())
        report.num_appended = appended
        return self._finish(report, timings, t0)

    def _finish(self, report: FrameReport, timings: dict, t0: float) -> FrameReport:
        timings["total"] = (time.perf_counter() - t0) * 1e3
        prefix = "keyframe." if report.keyframe else "skipped."
        for k, v in timings.items():
            self.totals_ms[prefix + k] = self.totals_ms.get(prefix + k, 0.0) + v
        report.timings_ms = timings
        report.num_gaussians = len(self.store)
        report.codebook_size = len(self.codebook)
        return report

    def _ensure_dense(self) -> None:
        if self.dense is None:
            D = self.codebook.dim
            self.dense = GaussianStore({"features": ((D,), torch.float32)}, self.device)
            self.dense.append(features=torch.zeros((len(self.store), D), device=self.device))

    def _pairs(self, frame: Frame, local: LocalGaussians) -> tuple[torch.Tensor, torch.Tensor]:
        empty = torch.zeros(0, dtype=torch.int64, device=self.device)
        if len(self.store) == 0 or len(local) == 0:
            return empty, empty
        h, w = local.grid
        if self._cpu_kernels:
            zmin, owner = cpu_kernels.nearest_per_cell_cpu(
                self.store["means"], frame.pose, frame.intrinsics, local.grid, self.config.stride
            )
        else:
            gidx, cell, z = project_to_grid(self.store["means"], frame.pose, frame.intrinsics, local.grid, self.config.stride)
            if gidx.numel() == 0:
                return empty, empty
            zmin, owner = nearest_per_cell(gidx, cell, z, h * w)
        return broader_fusion_pairs(local.depth, local.cell, zmin, owner, self.config)

    def _fuse(self, local: LocalGaussians, li: torch.Tensor, gi: torch.Tensor, l_idx: torch.Tensor, feats) -> None:
        if li.numel() == 0:
            return
        st = self.store
        if self._cpu_kernels and st["sem_w"].dtype == torch.float32 and self.dense is None:
            cpu_kernels.fuse_pairs_cpu(st, local, li, gi, l_idx)
            return
        wl, wg = local.confidence[li], st["confidence"][gi]
        # eq. 2a for the centres and the decoded attributes, in one pass over a packed [P, 10] block
        names = ("means", "colors", "scales", "opacities")
        lo = torch.cat([local.means[li], local.colors[li], local.scales[li], local.opacities[li, None]], 1)
        go = torch.cat([st["means"][gi], st["colors"][gi], st["scales"][gi], st["opacities"][gi, None]], 1)
        fused = weighted_mean(lo, go, wl, wg)
        for name, part in zip(names, fused.split([3, 3, 3, 1], dim=1), strict=True):
            st[name][gi] = part.squeeze(1) if name == "opacities" else part
        st["quats"][gi] = fuse_quaternions(local.quats[li], st["quats"][gi], wl, wg)
        # Semantics (Algorithm 1) with the confidences before this fusion.
        P, S = gi.numel(), st["sem_idx"].shape[1]
        pad_i = torch.zeros((P, 1), dtype=st["sem_idx"].dtype, device=self.device)
        pad_w = torch.zeros((P, 1), dtype=torch.float32, device=self.device)
        g_idx = torch.cat([st["sem_idx"][gi], pad_i], 1)
        g_w = torch.cat([st["sem_w"][gi].float(), pad_w], 1)
        new_idx, new_w = semantics.update_sparse_caches(g_idx, g_w, wg, l_idx[li], wl, wl)
        st["sem_idx"][gi] = new_idx[:, :S]
        st["sem_w"][gi] = new_w[:, :S].to(st["sem_w"].dtype)
        if self.dense is not None and feats is not None:
            has = l_idx[li] >= 0
            g = gi[has]
            self.dense["features"][g] = weighted_mean(feats[li[has]], self.dense["features"][g], wl[has], wg[has])
        st["confidence"][gi] = wl + wg  # eq. 2b

    def _append(self, local: LocalGaussians, li: torch.Tensor, l_idx: torch.Tensor, feats) -> int:
        keep = torch.ones(len(local), dtype=torch.bool, device=self.device)
        keep[li] = False
        new = torch.nonzero(keep).squeeze(1)
        n = int(new.numel())
        if n == 0:
            return 0
        S = self.store["sem_idx"].shape[1]
        sem_idx = torch.zeros((n, S), dtype=torch.int32, device=self.device)
        sem_w = torch.zeros((n, S), dtype=self.store["sem_w"].dtype, device=self.device)
        has = l_idx[new] >= 0
        sem_idx[:, 0] = torch.where(has, l_idx[new], 0).to(torch.int32)
        sem_w[:, 0] = torch.where(has, local.confidence[new], 0.0).to(sem_w.dtype)  # Omega_l(i, 0) = omega(i)
        self.store.append(
            means=local.means[new], colors=local.colors[new], scales=local.scales[new], quats=local.quats[new],
            opacities=local.opacities[new], confidence=local.confidence[new], sem_idx=sem_idx, sem_w=sem_w,
        )
        if self.dense is not None:
            D = self.dense.fields["features"][0][0]
            f = feats[new] if feats is not None else torch.zeros((n, D), device=self.device)
            self.dense.append(features=f)
        return n

    # ------------------------------------------------------------------ queries
    def gaussians(self) -> GaussianView:
        st = self.store
        return GaussianView(
            st["means"], st["scales"], st["quats"], st["opacities"], st["colors"], st["confidence"],
            st["sem_idx"], st["sem_w"], self.codebook.features,
            None if self.dense is None else self.dense["features"],
        )

    def _require_semantics(self, what: str) -> None:
        if self.codebook.dim is None:
            raise EmbeddingSpaceError(f"{what}: the map has no semantic features yet (no frame carried perception)")

    def query(self, text_embeddings: torch.Tensor) -> torch.Tensor:
        """Per-Gaussian cosine similarity with unit text embeddings [Q, D] (or [D]) -> [M, Q] (or [M]).

        Sparse mode: the codebook-based similarity (eq. 7-8). Gaussians without semantics score 0.
        """
        self._require_semantics("query")
        st = self.store
        if self.config.semantic_mode == "dense":
            return self._dense_scores(text_embeddings)
        return semantics.codebook_similarity(st["sem_idx"], st["sem_w"], self.codebook.features, text_embeddings)

    def _dense_scores(self, text_embeddings: torch.Tensor) -> torch.Tensor:
        t, single = semantics._as_queries(text_embeddings, self.codebook.dim, self.device)
        f = self.dense["features"]
        out = (f @ t.T) / f.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return out[:, 0] if single else out

    def classify(self, class_embeddings: torch.Tensor, return_probs: bool = False, temperature: float | None = None):
        """Class probabilities over C class prompts [C, D] (see :func:`semantics.classify`).

        Returns probs [M, C] if ``return_probs`` else (labels [M] int64 (-1 = no semantics), confidence [M]).
        """
        self._require_semantics("classify")
        temp = self.config.classify_temperature if temperature is None else float(temperature)
        st = self.store
        if self.config.semantic_mode == "dense":
            cos = self._dense_scores(class_embeddings)
            if cos.ndim == 1:
                cos = cos[:, None]
            probs = torch.softmax(temp * cos, dim=1)
            dead = self.dense["features"].abs().sum(1) == 0
            probs = torch.where(dead[:, None], torch.zeros_like(probs), probs)
            if return_probs:
                return probs
            conf, labels = probs.max(1)
            return torch.where(dead, -1, labels), conf
        return semantics.classify(
            st["sem_idx"], st["sem_w"], self.codebook.features, class_embeddings, temp, return_probs,
            self.config.classify_rule,
        )

    # -- search (self-contained: reads only gaussians(), query(), revision, config.semantic_mode) --
    def top_k(self, embeddings: torch.Tensor, k: int, *, boxes: int = 0, use_index: bool = True):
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
        # a map without semantics has no codebook: search falls back to query(), which says so
        return search(self.gaussians(), embeddings, k, revision=self.revision, cache=cache, query=self.query,
                      boxes=boxes, use_index=use_index, dense=self.config.semantic_mode == "dense")

    def search_cache_bytes(self) -> int:
        """Memory of the data :meth:`top_k` derived from the current map (entry index, codebook copy)."""
        cache = getattr(self, "_search_cache", None)
        return 0 if cache is None else cache.nbytes

    # ------------------------------------------------------------------ refinement
    def remove_floaters(self) -> int:
        """FreeSplat++-style weighted floater removal (supp. A.2 "Post Refinement").

        For every kept keyframe view, a Gaussian that projects onto a pixel with valid depth D and
        sits more than ``max(floater_margin_ratio * D, floater_margin_min)`` in front of it is a
        floater in that view. Opacity is scaled by ``1 - floaters / views that see it``; semantics
        are kept. Returns the number of Gaussians whose opacity was lowered.
        """
        M = len(self.store)
        if M == 0 or not self.views:
            return 0
        self.revision += 1
        means = self.store["means"]
        seen = torch.zeros(M, dtype=torch.float32, device=self.device)
        front = torch.zeros(M, dtype=torch.float32, device=self.device)
        for view in self.views:  # a loop over views, vectorised over Gaussians
            h, w = view.depth.shape
            gidx, cell, z = project_to_grid(means, view.pose, view.intrinsics, (h, w), 1)
            D = view.depth.reshape(-1)[cell].float()
            ok = D > self.config.depth_min
            gidx, z, D = gidx[ok], z[ok], D[ok]
            margin = torch.clamp_min(self.config.floater_margin_ratio * D, self.config.floater_margin_min)
            seen.index_add_(0, gidx, torch.ones_like(z))
            front.index_add_(0, gidx, (z < D - margin).float())
        ratio = torch.where(seen > 0, front / seen.clamp_min(1), torch.zeros_like(seen))
        self.store["opacities"].mul_(1.0 - ratio)
        return int((ratio > 0).sum())

    # ------------------------------------------------------------------ stats & state
    def stats(self) -> dict:
        st = self.store
        M, K = len(st), len(self.codebook)
        D = self.codebook.dim or 0
        geometry = st.nbytes(_GEOMETRY)
        field_bytes = st.nbytes(("sem_idx", "sem_w"))
        cb = self.codebook.nbytes()
        dense_bytes = self.dense.nbytes() if self.dense is not None else 0
        semantic = field_bytes + cb + dense_bytes
        dense_equiv = M * D * 4
        return {
            "frames_received": self.frames_received,
            "keyframes": self.num_keyframes,
            "skipped": self.num_skipped,
            "num_gaussians": M,
            "codebook_size": K,
            "feature_dim": self.codebook.dim,
            "embedding_space": self.codebook.space,
            "semantic_mode": self.config.semantic_mode,
            "memory": {
                "geometry_bytes": geometry,
                "sparse_field_bytes": field_bytes,
                "codebook_bytes": cb,
                "dense_feature_bytes": dense_bytes,
                "semantic_bytes": semantic,
                "dense_equivalent_bytes": dense_equiv,
                "compression_ratio": (dense_equiv / semantic) if semantic else None,
            },
            # mean milliseconds per stage: "keyframe.<stage>" over keyframes, "skipped.<stage>" over skipped frames
            "mean_ms": {
                k: v / max(self.num_keyframes if k.startswith("keyframe.") else self.num_skipped, 1)
                for k, v in self.totals_ms.items()
            },
        }

    def state_dict(self) -> dict:
        """Everything needed to restore the map exactly (CPU tensors + plain Python values)."""
        return {
            "version": STATE_VERSION,
            "config": self.config.to_dict(),
            "store": self.store.state_dict(),
            "dense": None if self.dense is None else self.dense.state_dict(),
            "codebook": self.codebook.state_dict(),
            "keyframes": self.keyframes.state_dict(),
            "views": [
                {"depth": v.depth.cpu().clone(), "pose": v.pose.clone(), "intrinsics": asdict(v.intrinsics)}
                for v in self.views
            ],
            "counters": {
                "frames_received": self.frames_received,
                "keyframes": self.num_keyframes,
                "skipped": self.num_skipped,
                "totals_ms": dict(self.totals_ms),
            },
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore from :meth:`state_dict` (the config in the state must match this mapper's, except device)."""
        self.revision += 1
        try:
            if state.get("version") != STATE_VERSION:
                raise StateError(f"state version {state.get('version')!r}, expected {STATE_VERSION}")
            theirs = dict(state["config"], device=self.config.device)
            if theirs != self.config.to_dict():
                diff = sorted(k for k in theirs if theirs[k] != self.config.to_dict().get(k))
                raise StateError(f"state was saved with other settings: {', '.join(diff)}")
            self.store.load_state_dict(state["store"])
            if state["dense"] is not None:
                D = state["dense"]["features"].shape[1]
                self.dense = GaussianStore({"features": ((D,), torch.float32)}, self.device)
                self.dense.load_state_dict(state["dense"])
            else:
                self.dense = None
            self.codebook.load_state_dict(state["codebook"])
            self.keyframes.load_state_dict(state["keyframes"])
            self.views = [
                _View(v["depth"].to(self.device), v["pose"].clone(), Intrinsics(**v["intrinsics"])) for v in state["views"]
            ]
            c = state["counters"]
            self.frames_received, self.num_keyframes, self.num_skipped = c["frames_received"], c["keyframes"], c["skipped"]
            self.totals_ms = dict(c["totals_ms"])
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, StateError):
                raise
            raise StateError(f"cannot load state: {exc}") from exc

    @classmethod
    def from_state_dict(cls, state: dict, device: str | None = None, perception=None) -> OnlineMapper:
        config = MapConfig.from_dict(state["config"])
        if device is not None:
            config = config.replace(device=device)
        mapper = cls(config, perception)
        mapper.load_state_dict(state)
        return mapper
