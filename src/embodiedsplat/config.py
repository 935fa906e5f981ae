"""MapConfig: every tunable of the online mapper, validated in one place."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch

from .errors import ConfigError

CODEBOOK_DTYPES = ("float32", "float16", "int8", "int9", "int10", "int11", "int12")
"""Values of :attr:`MapConfig.codebook_dtype` ("intN": :mod:`embodiedsplat.packed_codebook`)."""

SEMANTIC_WEIGHT_DTYPES = ("float32", "float16", "uint8")
"""Values of :attr:`MapConfig.semantic_weight_dtype` ("uint8": :mod:`embodiedsplat.quantized`)."""

RETIRED_SETTINGS = frozenset({"cpu_kernels"})
"""Settings older versions saved that no longer exist; :meth:`MapConfig.from_dict` drops them.
``cpu_kernels`` (numba on/off) became the runtime ``backend`` argument of ``OnlineMapper``."""


@dataclass(frozen=True)
class MapConfig:
    """Configuration of :class:`~embodiedsplat.OnlineMapper`.

    Defaults follow the paper and the official implementation where they name a value
    (supp. A.1-A.2); the rest are documented choices of this implementation.
    """

    device: str = "cpu"
    """Torch device of the map ("cpu", "cuda", "cuda:1", ...)."""

    # --- input validation (supp. A.1 "Using Ground-Truth Depth Maps") ---
    depth_min: float = 1e-3
    """Depth values <= this (metres) are treated as holes."""
    depth_max: float = 10.0
    """Depth values >= this (metres) are treated as holes."""
    rotation_tolerance: float = 1e-3
    """Max abs entry of R^T R - I accepted for a pose rotation."""

    # --- depth source (supp. A "Local gaussian triplets"; embodiedsplat.depth) ---
    depth_source: str = "auto"
    """Where a keyframe's depth comes from: "sensor" (the frame's depth), "mvs" (plane-sweep stereo against
    recent keyframes, for colour-only frames), "completion" (sensor depth, holes filled by mvs), "supplied"
    (depth computed by the sender, with ``Frame.depth_confidence``) or a registered name; "auto": sensor
    for frames with depth, mvs for frames without."""
    mvs_width: int = 160
    """Working width (pixels) of the stereo matcher; the depth is estimated there and upsampled."""
    mvs_planes: int = 24
    """Depth hypotheses of the plane sweep (uniform in inverse depth); a range wider than this many planes
    0.05 / m apart gets more, up to 3x (the default range, before the map has one)."""
    mvs_references: int = 5
    """Reference keyframes per stereo frame."""
    mvs_confidence_min: float = 0.1
    """Stereo pixels below this confidence get no depth (no Gaussian); above, the confidence scales omega
    (0.1: AbsRel 0.113, delta < 1.25 0.868 over 62 % of the pixels on 7-Scenes, docs/performance.md)."""
    mvs_depth_range: tuple[float, float] = (0.3, 8.0)
    """(near, far) metres the plane sweep covers while the map has too few Gaussians in view to tell."""

    # --- keyframes (supp. A.1 "Keyframe Selection", eq. 9) ---
    keyframe_distance: float = 0.1
    """A frame becomes a keyframe when dist(T_rel) to the last keyframe exceeds this."""
    warmup_frames: int = 0
    """The first N frames are all taken as keyframes (supp. A.2 warm-up; 0 = off)."""

    # --- local Gaussians (Sec. 3) ---
    stride: int = 2
    """Pixel stride of the pixel-aligned local Gaussians (official code: half resolution)."""
    opacity: float = 0.9
    """Initial opacity of a local Gaussian."""
    thickness_ratio: float = 0.1
    """Scale along the surface normal, relative to the in-plane pixel footprint ..."""
    depth_noise: tuple[float, float] = (0.0012, 0.0019)
    """... but at least the sensor's axial noise sigma(d) = a + b d^2 metres (Kinect v1 model of Nguyen
    et al. 2012): a surface is only known to within its depth noise. (0, 0) turns the floor off."""
    confidence_depth: float = 3.0
    """Depth (m) at which the depth term of the confidence omega drops to 1/2 (see local_gaussians)."""
    min_confidence: float = 0.05
    """Lower clamp of omega so that fusion weights never vanish."""

    # --- pairing (supp. A.2 "Gaussians Fusion", broader fusion) ---
    fuse_delta_ratio: float = 0.05
    fuse_delta_min: float = 0.1
    """delta = max(fuse_delta_ratio * d, fuse_delta_min): fuse when d_l - min d_g > -delta."""
    fuse_occluded_ratio: float = 0.05
    fuse_occluded_max: float = 15.0
    """upper = max(fuse_occluded_ratio * d, fuse_occluded_max): fuse when d_l - min d_g < upper."""

    # --- semantics (Sec. 4.1, Algorithm 1, eq. 7-8) ---
    cache_length: int = 6
    """L of the paper: L-1 live (index, weight) slots per Gaussian plus one scratch slot."""
    semantic_mode: str = "sparse"
    """"sparse": codebook + sparse coefficient field (the paper). "dense": a D-dim confidence-weighted
    feature per Gaussian (eq. 3, no codebook), the memory-heavy baseline."""
    classify_temperature: float = 100.0
    """Temperature of the class softmax (official code: 100)."""
    classify_rule: str = "feature-softmax"
    """"feature-softmax" (default): softmax(temperature * eq. 8 score), i.e. the class posterior of the fused
    feature, the rule the dense baseline uses. "entry-softmax" (the official code's rule): softmax(temperature
    * cos) per codebook entry, then the sparse weighted sum of those distributions. On the realistic synthetic
    benchmark (docs/evaluation.md) the feature rule puts sparse L = 6 within 0.5 mIoU of dense, the entry rule
    6 points below it (a confidently wrong entry votes as much as a right one)."""
    smoothing: str = "none"
    """Default of ``smooth`` in :meth:`~embodiedsplat.OnlineMapper.classify` / ``query``: "none", or
    "superpoints" (each Gaussian's probabilities / scores become the mean over its superpoint, a smooth,
    similarly coloured piece of surface: :mod:`embodiedsplat.regions`)."""
    region_voxel: float = 0.05
    """Voxel side (metres) of the superpoint graph (:func:`embodiedsplat.regions.superpoints`)."""
    semantic_weight_dtype: str = "float32"
    """Storage of the weight cache: "float32", "float16" (halves the field's weight bytes) or "uint8":
    the quantised field of :mod:`embodiedsplat.quantized` (int16 ids while the codebook holds <= 32,767
    entries, max-scaled uint8 weights (the largest in [128, 255]), a float16 fusion scale; with a float16 codebook
    ~68 MB at paper scale, with codebook_dtype="int11" 63.6 MB)."""
    codebook_dtype: str = "float32"
    """Storage of the codebook: "float32", "float16", or "int8" .. "int12": N-bit codes of each entry after a
    fixed rotation, with a float32 scale per entry (:mod:`embodiedsplat.packed_codebook`; rounded once, at
    append). "int11" with ``semantic_weight_dtype="uint8"`` is the memory-saving configuration: 63.6 MB at
    paper scale, max score error 1.2e-3, 20-class labels 99.93% as float32 (docs/performance.md, session 8);
    "int8" moves ~0.5% of labels. Queries read the codes in place (no float copy of the codebook)."""

    # --- full variant (Sec. 4.2 "Geometry-aware 3D Semantic Features", "2D-3D Ensemble") ---
    variant: str = "fast"
    """"fast": EmbodiedSplat-fast (2D features only). "full": adds the 3D feature field (sparse U-Net +
    memory adapter, GRU fusion, decoder D_sem), queried with ``features="3d"`` or ``"ensemble"``."""
    full_checkpoint: str | None = None
    """Weights of the full variant's networks: None = the shipped ones (docs/full-variant.md), or a path."""
    ensemble_tau: float = 0.6
    """tau of the 2D-3D ensemble, P = max(P2D, P3D)^tau * min(P2D, P3D)^(1 - tau), in [0.5, 1]."""

    # --- post refinement (supp. A.2, FreeSplat++ weighted floater removal) ---
    floater_margin_ratio: float = 0.05
    floater_margin_min: float = 0.05
    """A Gaussian is a floater in a view when it sits more than max(ratio * D, min) in front of depth D."""
    keep_keyframe_depth: bool = True
    """Keep each keyframe's (strided) depth and pose so floater removal can run after the stream."""

    gravity: tuple[float, float, float] | None = None
    """Direction of gravity in world coordinates (e.g. from the agent's IMU), handed to the perception's
    structure prior (``Perception.for_map``); None: the prior estimates it from the depth."""

    extra: dict = field(default_factory=dict)
    """Free-form settings for callers (ignored by the engine, kept in state dicts)."""

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0):
                raise ConfigError(name, f"got {value!r}, expected a number > 0")

        for name in (
            "depth_max", "keyframe_distance", "confidence_depth", "fuse_delta_min",
            "fuse_occluded_max", "classify_temperature", "rotation_tolerance", "region_voxel",
        ):
            positive(name)
        if not 0 <= self.depth_min < self.depth_max:
            raise ConfigError("depth_min", f"got {self.depth_min!r}, expected 0 <= depth_min < depth_max")
        if isinstance(self.depth_noise, (list, tuple)) and len(self.depth_noise) == 2:
            object.__setattr__(self, "depth_noise", tuple(self.depth_noise))  # lists (JSON) compare as tuples
        else:
            raise ConfigError("depth_noise", f"got {self.depth_noise!r}, expected two numbers >= 0 (a, b)")
        if any(not (isinstance(v, (int, float)) and v >= 0) for v in self.depth_noise):
            raise ConfigError("depth_noise", f"got {self.depth_noise!r}, expected two numbers >= 0 (a, b)")
        if self.gravity is not None:
            g = tuple(self.gravity) if isinstance(self.gravity, (list, tuple)) else ()
            if len(g) != 3 or not all(isinstance(v, (int, float)) and v == v and abs(v) < float("inf") for v in g) \
                    or not any(g):
                raise ConfigError("gravity", f"got {self.gravity!r}, expected 3 finite numbers, not all zero")
            object.__setattr__(self, "gravity", tuple(float(v) for v in g))
        if not (isinstance(self.depth_source, str) and 0 < len(self.depth_source) <= 64):
            raise ConfigError("depth_source", f"got {self.depth_source!r}, expected a depth source name")
        for name, lo, hi in (("mvs_width", 16, 4096), ("mvs_planes", 8, 512), ("mvs_references", 1, 8)):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi):
                raise ConfigError(name, f"got {v!r}, expected an integer in [{lo}, {hi}]")
        if not (isinstance(self.mvs_confidence_min, (int, float)) and 0 <= self.mvs_confidence_min < 1):
            raise ConfigError("mvs_confidence_min", f"got {self.mvs_confidence_min!r}, expected in [0, 1)")
        r = self.mvs_depth_range
        if not (isinstance(r, (list, tuple)) and len(r) == 2 and all(isinstance(v, (int, float)) for v in r)
                and 0 < r[0] < r[1] < float("inf")):
            raise ConfigError("mvs_depth_range", f"got {r!r}, expected (near, far) metres with 0 < near < far")
        object.__setattr__(self, "mvs_depth_range", (float(r[0]), float(r[1])))
        if not (isinstance(self.stride, int) and self.stride >= 1):
            raise ConfigError("stride", f"got {self.stride!r}, expected an integer >= 1")
        if not (isinstance(self.cache_length, int) and self.cache_length >= 2):
            raise ConfigError("cache_length", f"got {self.cache_length!r}, expected an integer >= 2")
        if not (isinstance(self.warmup_frames, int) and self.warmup_frames >= 0):
            raise ConfigError("warmup_frames", f"got {self.warmup_frames!r}, expected an integer >= 0")
        if not 0 < self.opacity < 1:
            raise ConfigError("opacity", f"got {self.opacity!r}, expected 0 < opacity < 1")
        if not 0 < self.min_confidence <= 1:
            raise ConfigError("min_confidence", f"got {self.min_confidence!r}, expected in (0, 1]")
        if self.classify_rule not in ("entry-softmax", "feature-softmax"):
            raise ConfigError(
                "classify_rule", f"got {self.classify_rule!r}, expected 'entry-softmax' or 'feature-softmax'"
            )
        if self.smoothing not in ("none", "superpoints"):
            raise ConfigError("smoothing", f"got {self.smoothing!r}, expected 'none' or 'superpoints'")
        if self.semantic_mode not in ("sparse", "dense"):
            raise ConfigError("semantic_mode", f"got {self.semantic_mode!r}, expected 'sparse' or 'dense'")
        if self.semantic_weight_dtype not in SEMANTIC_WEIGHT_DTYPES:
            raise ConfigError("semantic_weight_dtype",
                              f"got {self.semantic_weight_dtype!r}, expected 'float32', 'float16' or 'uint8'")
        if self.codebook_dtype not in CODEBOOK_DTYPES:
            raise ConfigError("codebook_dtype",
                              f"got {self.codebook_dtype!r}, expected one of {', '.join(map(repr, CODEBOOK_DTYPES))}")
        if self.variant not in ("fast", "full"):
            raise ConfigError("variant", f"got {self.variant!r}, expected 'fast' or 'full'")
        if self.full_checkpoint is not None and not (isinstance(self.full_checkpoint, str) and self.full_checkpoint):
            raise ConfigError("full_checkpoint", f"got {self.full_checkpoint!r}, expected None or a file path")
        if not (isinstance(self.ensemble_tau, (int, float)) and 0.5 <= self.ensemble_tau <= 1):
            raise ConfigError("ensemble_tau", f"got {self.ensemble_tau!r}, expected a number in [0.5, 1]")
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as exc:
            raise ConfigError("device", f"got {self.device!r}, not a torch device ({exc})") from None

    def replace(self, **changes) -> MapConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> MapConfig:
        """Build from :meth:`to_dict` output. Settings that left the config are dropped (see
        :data:`RETIRED_SETTINGS`), so dicts saved by older versions still load."""
        values = {k: v for k, v in values.items() if k not in RETIRED_SETTINGS}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(unknown[0], f"unknown setting (known: {', '.join(sorted(known))})")
        return cls(**values)
