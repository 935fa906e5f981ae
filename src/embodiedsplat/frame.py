"""Frame and camera: the one place that turns caller input into validated tensors.

A :class:`Frame` is validated when it is built; anything wrong raises :class:`FrameError`
naming the field, the value and what was expected. Checks that depend on map settings
(valid depth range, codebook dimension and embedding space) run in the mapper before it
touches any state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .errors import FrameError

ArrayLike = "np.ndarray | torch.Tensor"

F32_MAX = float(np.finfo(np.float32).max)
DEFAULT_WORLD_BOUND_M = 1e4     # |pose translation| per axis; float32 keeps ~1 mm steps out to 10 km
FOCAL_RANGE_PX = (0.1, 1e6)     # fx, fy of a real camera (0.1 px is a ~180 degree view at any size)
PRINCIPAL_MAX_PX = 1e6         # |cx|, |cy|: far off-centre crops are allowed, numbers that lose all precision not
DEPTH_SCALE_RANGE = (1e-3, 1e6)  # raw depth units per metre (1 = metres, 1000 = mm, 5000 = TUM)
MAX_NAME_CHARS = 256            # embedding_space and other short names carried by a frame


def check_finite32(field: str, value) -> float:
    """``value`` as a float that is finite in float32 (what the map stores); FrameError otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise FrameError(field, f"got {value!r}, expected a finite number")
    v = float(value)
    if not np.isfinite(v) or abs(v) > F32_MAX:
        raise FrameError(field, f"got {value!r}, expected a number finite in float32 (|x| <= {F32_MAX:.4g})")
    return v


def check_intrinsics(K: Intrinsics, field: str = "intrinsics") -> Intrinsics:
    """Sane pinhole intrinsics: focal lengths within :data:`FOCAL_RANGE_PX`, the principal point within
    +-:data:`PRINCIPAL_MAX_PX` (checked for caller input; the constructor only asks for float32 numbers)."""
    lo, hi = FOCAL_RANGE_PX
    for name in ("fx", "fy"):
        v = getattr(K, name)
        if not lo <= v <= hi:
            raise FrameError(f"{field}.{name}", f"got {v!r}, expected a focal length in [{lo:g}, {hi:g}] pixels")
    for name in ("cx", "cy"):
        v = getattr(K, name)
        if not abs(v) <= PRINCIPAL_MAX_PX:
            raise FrameError(f"{field}.{name}", f"got {v!r}, expected a principal point within "
                             f"+-{PRINCIPAL_MAX_PX:g} pixels")
    return K


def check_depth_scale(scale, field: str = "depth_scale") -> float:
    """Raw depth units per metre within :data:`DEPTH_SCALE_RANGE`."""
    v = check_finite32(field, scale)
    lo, hi = DEPTH_SCALE_RANGE
    if not lo <= v <= hi:
        raise FrameError(field, f"got {scale!r}, expected raw units per metre in [{lo:g}, {hi:g}]")
    return v


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (OpenCV convention, pixel centres at integer coordinates)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            check_finite32(f"intrinsics.{name}", getattr(self, name))
        for name in ("fx", "fy"):  # > 0 once stored as float32 (1e-300 is 0 there and divides by zero)
            if np.float32(getattr(self, name)) <= 0:
                raise FrameError(f"intrinsics.{name}", f"got {getattr(self, name)!r}, expected > 0 (in float32)")

    @classmethod
    def from_matrix(cls, K) -> Intrinsics:
        """From a 3x3 (or 4x4) camera matrix."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape not in ((3, 3), (4, 4)):
            raise FrameError("intrinsics", f"got a matrix of shape {K.shape}, expected 3x3 or 4x4")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    def scaled(self, sx: float, sy: float | None = None) -> Intrinsics:
        """Intrinsics of the image resized by (sx, sy) (pixel-centre aware)."""
        sy = sx if sy is None else sy
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)

    def matrix(self) -> torch.Tensor:
        """3x3 float64 camera matrix K."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=torch.float64
        )


def _as_tensor(field: str, value) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()  # frames live on the CPU; the mapper moves what it needs
    if isinstance(value, np.ndarray):
        arr = np.ascontiguousarray(value)
        return torch.from_numpy(arr if arr.flags.writeable else arr.copy())
    raise FrameError(field, f"got {type(value).__name__}, expected a numpy array or torch tensor")


def check_pose(pose, tolerance: float = 1e-3, field: str = "pose",
               world_bound: float = DEFAULT_WORLD_BOUND_M) -> torch.Tensor:
    """Validate a 4x4 rigid camera-to-world transform; returns it as float64 [4, 4].

    The translation must lie within ``world_bound`` metres of the origin on each axis: a camera at
    1e308 m is finite in float64 but puts inf into every float32 Gaussian it adds.

    The checks run in numpy: a dozen tiny torch ops each release and retake the GIL, which under a
    busy thread (a server's event loop) cost up to a switch interval each (0.08 -> 110 ms measured).
    """
    t = _as_tensor(field, pose)
    if tuple(t.shape) != (4, 4):
        raise FrameError(field, f"got shape {tuple(t.shape)}, expected (4, 4)")
    if not (t.dtype.is_floating_point):
        raise FrameError(field, f"got dtype {t.dtype}, expected a floating dtype")
    m = np.array(t.numpy() if t.dtype != torch.bfloat16 else t.float().numpy(), dtype=np.float64)  # a copy
    # the checks on 16 Python floats: each numpy call on a 4x4 costs more than the arithmetic (this runs
    # for every streamed frame, on a server's event loop and its session worker: 0.13 -> ~0.02 ms)
    v = m.ravel().tolist()
    if not all(map(math.isfinite, v)):
        raise FrameError(field, "contains NaN or inf, expected a finite 4x4 matrix")
    biggest = max(map(abs, v))
    if biggest > F32_MAX:
        raise FrameError(field, f"has a value of magnitude {biggest:.4g}, expected finite in float32")
    if not (math.isfinite(world_bound) and world_bound > 0):
        raise FrameError("world_bound", f"got {world_bound!r}, expected a finite number of metres > 0")
    trans = [v[3], v[7], v[11]]
    if max(map(abs, trans)) > world_bound:
        raise FrameError(field, f"translation {trans} is outside the world bound: expected each "
                         f"coordinate within +-{world_bound:g} m")
    bottom = v[12:16]
    # np.allclose(bottom, [0, 0, 0, 1], rtol=1e-5, atol=1e-6): |a - b| <= atol + rtol * |b|
    if not all(abs(a - b) <= 1e-6 + 1e-5 * abs(b) for a, b in zip(bottom, (0.0, 0.0, 0.0, 1.0))):
        raise FrameError(field, f"last row is {bottom}, expected [0, 0, 0, 1]")
    r = (v[0:3], v[4:7], v[8:11])   # rows of R
    err = max(abs(r[0][i] * r[0][j] + r[1][i] * r[1][j] + r[2][i] * r[2][j] - (i == j))
              for i in range(3) for j in range(3))   # max |R^T R - I|
    if err > tolerance:
        raise FrameError(field, f"rotation is not orthonormal (max |R^T R - I| = {err:.3g} > {tolerance:g})")
    det = (r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
           + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]))
    if det < 0:
        raise FrameError(field, f"rotation has determinant {det:.3g}, expected +1 (a reflection was given)")
    return torch.from_numpy(m)


@dataclass(frozen=True, eq=False)
class Frame:
    """One posed RGB-D observation, with optional 2D perception output.

    Attributes:
        rgb: [H, W, 3] uint8 colour.
        depth: [H, W] float32 metres, or None (a colour-only frame: the map's depth source estimates it,
            ``MapConfig.depth_source``); holes are any value outside the map's valid range (e.g. 0).
        intrinsics: pinhole intrinsics of ``rgb`` and ``depth`` (registered, same resolution).
        pose: [4, 4] float64 camera-to-world, OpenCV axes (x right, y down, z forward).
        timestamp: seconds (informational).
        instance_ids: optional [H, W] int64 instance id per pixel, -1 = no instance.
            Ids index rows of ``instance_features``.
        instance_features: optional [M_t, D] float32 feature per instance (need not be unit norm;
            the mapper normalises).
        embedding_space: name of the space of ``instance_features`` (e.g. "conse-effnetlite0-minilm").
        world_bound: metres; each coordinate of the pose translation must lie within +-world_bound.
        depth_confidence: optional [H, W] float confidence in [0, 1] of each depth pixel (depth source
            "supplied"; 0 = no depth); needs ``depth``.

    Inputs may be numpy arrays or torch tensors; they are stored as CPU tensors. Construction
    validates shapes, dtypes and the pose and raises :class:`FrameError` on the first problem.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    intrinsics: Intrinsics
    pose: torch.Tensor
    timestamp: float = 0.0
    instance_ids: torch.Tensor | None = None
    instance_features: torch.Tensor | None = None
    embedding_space: str | None = None
    rotation_tolerance: float = 1e-3
    world_bound: float = DEFAULT_WORLD_BOUND_M
    depth_confidence: torch.Tensor | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        rgb = _as_tensor("rgb", self.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise FrameError("rgb", f"got shape {tuple(rgb.shape)}, expected (H, W, 3)")
        if rgb.dtype != torch.uint8:
            raise FrameError("rgb", f"got dtype {rgb.dtype}, expected torch.uint8 / numpy uint8")
        H, W = rgb.shape[:2]
        if H < 2 or W < 2:
            raise FrameError("rgb", f"got size {W}x{H}, expected at least 2x2 pixels")
        depth = None if self.depth is None else _as_tensor("depth", self.depth)
        if depth is not None:
            if tuple(depth.shape) != (H, W):
                raise FrameError("depth", f"got shape {tuple(depth.shape)}, expected ({H}, {W}) to match rgb")
            if depth.dtype not in (torch.float32, torch.float64, torch.float16):
                hint = " (use Frame.from_uint16_depth for sensor millimetres)" if not depth.is_floating_point() else ""
                raise FrameError("depth", f"got dtype {depth.dtype}, expected float32 metres{hint}")
            depth = depth.to(torch.float32).contiguous()
        conf = self.depth_confidence
        if conf is not None:
            if depth is None:
                raise FrameError("depth_confidence", "given without depth: a confidence needs the depth it rates")
            conf = _as_tensor("depth_confidence", conf)
            if tuple(conf.shape) != (H, W) or not conf.is_floating_point():
                raise FrameError("depth_confidence", f"got {tuple(conf.shape)} {conf.dtype}, expected ({H}, {W}) float")
            conf = conf.to(torch.float32)
            if not bool(((conf >= 0) & (conf <= 1)).all()):   # NaN fails both
                raise FrameError("depth_confidence", "expected values in [0, 1] (no NaN)")
            conf = conf.contiguous()
        if not isinstance(self.intrinsics, Intrinsics):
            raise FrameError("intrinsics", f"got {type(self.intrinsics).__name__}, expected Intrinsics")
        check_intrinsics(self.intrinsics)
        pose = check_pose(self.pose, self.rotation_tolerance, world_bound=self.world_bound)
        if not isinstance(self.timestamp, (int, float)) or not np.isfinite(self.timestamp):
            raise FrameError("timestamp", f"got {self.timestamp!r}, expected a finite number of seconds")

        ids, feats = self.instance_ids, self.instance_features
        if (ids is None) != (feats is None):
            raise FrameError(
                "instance_ids" if ids is None else "instance_features",
                "missing: instance_ids and instance_features must be given together",
            )
        if ids is not None:
            ids = _as_tensor("instance_ids", ids)
            if tuple(ids.shape) != (H, W):
                raise FrameError("instance_ids", f"got shape {tuple(ids.shape)}, expected ({H}, {W})")
            if ids.is_floating_point() or ids.dtype == torch.bool:
                raise FrameError("instance_ids", f"got dtype {ids.dtype}, expected an integer dtype")
            ids = ids.to(torch.int64)
            feats = _as_tensor("instance_features", feats)
            if feats.ndim != 2 or feats.shape[1] < 1:
                raise FrameError(
                    "instance_features", f"got shape {tuple(feats.shape)}, expected (M_t, D) with D >= 1"
                )
            if not feats.is_floating_point():
                raise FrameError("instance_features", f"got dtype {feats.dtype}, expected a float dtype")
            feats = feats.to(torch.float32)
            if not torch.isfinite(feats).all():
                raise FrameError("instance_features", "contains NaN or inf (in float32)")
            norms = feats.norm(dim=1)
            if not torch.isfinite(norms).all():   # e.g. 1e30 entries: finite, but the norm overflows
                bad = int(torch.nonzero(~torch.isfinite(norms))[0, 0])
                raise FrameError("instance_features", f"row {bad} has a norm beyond float32, expected "
                                 "|features| < 1e19 per row")
            if feats.shape[0] and (norms <= 1e-12).any():
                bad = int(torch.nonzero(norms <= 1e-12)[0, 0])
                raise FrameError("instance_features", f"row {bad} has zero norm, cannot be normalised")
            m = feats.shape[0]
            lo, hi = (int(ids.min()), int(ids.max())) if ids.numel() else (-1, -1)
            if lo < -1 or hi >= m:
                raise FrameError(
                    "instance_ids",
                    f"values span [{lo}, {hi}], expected -1 (no instance) or 0..{m - 1} "
                    f"for {m} instance features",
                )
            if self.embedding_space is not None and not isinstance(self.embedding_space, str):
                raise FrameError("embedding_space", f"got {self.embedding_space!r}, expected a string")
            if self.embedding_space is not None and len(self.embedding_space) > MAX_NAME_CHARS:
                raise FrameError("embedding_space", f"got {len(self.embedding_space)} characters, expected "
                                 f"at most {MAX_NAME_CHARS}")
        set_(self, "rgb", rgb.contiguous())
        set_(self, "depth", depth)
        set_(self, "depth_confidence", conf)
        set_(self, "pose", pose)
        set_(self, "instance_ids", None if ids is None else ids.contiguous())
        set_(self, "instance_features", None if feats is None else feats.contiguous())

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def has_depth(self) -> bool:
        return self.depth is not None

    def with_depth(self, depth, depth_confidence=None) -> Frame:
        """A copy of this frame with another depth (e.g. the one the map's depth source estimated)."""
        return Frame(
            self.rgb, depth, self.intrinsics, self.pose, self.timestamp, self.instance_ids,
            self.instance_features, self.embedding_space, self.rotation_tolerance, self.world_bound, depth_confidence,
        )

    @property
    def has_perception(self) -> bool:
        return self.instance_ids is not None

    def with_perception(
        self, instance_ids, instance_features, embedding_space: str | None = None
    ) -> Frame:
        """A copy of this frame carrying perception output (validated)."""
        return Frame(
            self.rgb, self.depth, self.intrinsics, self.pose, self.timestamp,
            instance_ids, instance_features, embedding_space, self.rotation_tolerance, self.world_bound,
            self.depth_confidence,
        )

    @staticmethod
    def depth_from_uint16(depth, scale: float = 1000.0, invalid: tuple[int, ...] = (0, 65535)) -> torch.Tensor:
        """uint16 sensor depth -> float32 metres; ``invalid`` raw values become 0 (a hole).

        Args:
            depth: [H, W] uint16 (numpy) or int tensor of raw sensor units.
            scale: raw units per metre (1000 for millimetres, 5000 for TUM).
        """
        scale = check_depth_scale(scale)
        raw = np.asarray(depth) if not isinstance(depth, torch.Tensor) else depth.cpu().numpy()
        if raw.ndim != 2:
            raise FrameError("depth", f"got shape {raw.shape}, expected (H, W)")
        if raw.dtype.kind not in "ui":
            raise FrameError("depth", f"got dtype {raw.dtype}, expected an unsigned integer (uint16) depth")
        raw = raw.astype(np.int64)
        metres = (raw / float(scale)).astype(np.float32)
        metres[np.isin(raw, np.asarray(invalid, dtype=np.int64))] = 0.0
        return torch.from_numpy(metres)

    @classmethod
    def from_uint16_depth(cls, rgb, depth_u16, intrinsics: Intrinsics, pose, scale: float = 1000.0, **kw) -> Frame:
        """Build a frame from raw uint16 depth (``scale`` units per metre; 0 and 65535 are holes)."""
        return cls(rgb, cls.depth_from_uint16(depth_u16, scale), intrinsics, pose, **kw)
