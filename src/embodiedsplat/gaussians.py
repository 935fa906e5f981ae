"""Gaussian storage (a growable structure of arrays) and per-frame local Gaussians from depth.

:func:`local_gaussians` dispatches on ``backend`` ("auto"|"numba"|"torch", see
:mod:`embodiedsplat.backends`): :func:`local_gaussians_torch` is the reference (any device), the
numba kernel (``_gaussians_numba``) computes the same on CPU.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import torch

from . import _gaussians_numba
from .backends import resolve_backend
from .config import MapConfig
from .errors import FrameError, StateError
from .frame import Frame
from .geometry import quaternion_from_matrix, quaternion_multiply, quaternion_z_to


class GaussianStore:
    """Growable structure of arrays on one device.

    Each field is a tensor of ``[capacity, *shape]``; rows ``[0, len)`` are live. Appends grow the
    capacity geometrically (x1.5) so that a stream of appends costs amortised O(1) per row.
    """

    def __init__(self, fields: dict[str, tuple[tuple[int, ...], torch.dtype]], device, capacity: int = 0):
        self.fields = dict(fields)
        self.device = torch.device(device)
        self.size = 0
        self.data = {
            name: torch.zeros((capacity, *shape), dtype=dtype, device=self.device)
            for name, (shape, dtype) in self.fields.items()
        }
        self._snapshots: list = []   # open deferred copies (state_dict(copy=False)) and RowWrites trackers
        self._watchers: list = []   # told of every in-place write (``watch``), e.g. ``fusion.BlockBounds``

    def __len__(self) -> int:
        return self.size

    @property
    def capacity(self) -> int:
        return next(iter(self.data.values())).shape[0] if self.data else 0

    def reserve(self, capacity: int) -> None:
        if capacity <= self.capacity:
            return
        for name, old in self.data.items():
            # rows past ``len`` are never read, so they need no zero fill (half the cost of a growth)
            new = torch.empty((capacity, *old.shape[1:]), dtype=old.dtype, device=self.device)
            new[: self.size] = old[: self.size]
            self.data[name] = new

    def append(self, **rows: torch.Tensor) -> None:
        """Append N rows; every field must be given with leading dimension N."""
        if set(rows) != set(self.fields):
            raise KeyError(f"append needs exactly the fields {sorted(self.fields)}, got {sorted(rows)}")
        n = next(iter(rows.values())).shape[0]
        if n == 0:
            return
        need = self.size + n
        if need > self.capacity:
            self.reserve(max(need, int(self.capacity * 1.5) + 1024))
        for name, value in rows.items():
            self.data[name][self.size : need] = value
        self.size = need

    def append_rows(self, sources: dict[str, torch.Tensor], rows: torch.Tensor) -> None:
        """Append rows ``rows`` [n] int64 of ``sources[name]`` ([N, *shape], one per field, on the store's
        device): :meth:`append` of ``{name: src.index_select(0, rows)}``, gathered straight into the store."""
        if set(sources) != set(self.fields):
            raise KeyError(f"append_rows needs exactly the fields {sorted(self.fields)}, got {sorted(sources)}")
        n = int(rows.shape[0])
        if n == 0:
            return
        need = self.size + n
        if need > self.capacity:
            self.reserve(max(need, int(self.capacity * 1.5) + 1024))
        for name, src in sources.items():
            dst = self.data[name][self.size : need]
            if src.dtype == dst.dtype:
                torch.index_select(src, 0, rows, out=dst)
            else:
                dst.copy_(src.index_select(0, rows))
        self.size = need

    def __getitem__(self, name: str) -> torch.Tensor:
        """The live rows ``[len, *shape]`` of a field (a view: writes go to the store)."""
        return self.data[name][: self.size]

    def nbytes(self, names=None) -> int:
        """Bytes of the live rows of the fields ``names`` (all fields: None)."""
        names = self.fields if names is None else names
        return sum(self[n].element_size() * self[n].numel() for n in names)

    def held_nbytes(self) -> int:
        """Bytes the store's buffers hold: every field at its capacity (growth slack included)."""
        return sum(t.element_size() * t.numel() for t in self.data.values())

    def will_write(self, rows: torch.Tensor | None) -> None:
        """Say that live rows are about to be written in place: ``rows`` [k] int64 (None: all rows; a row
        given twice is saved twice, harmlessly). Every in-place write of live rows must be preceded by this
        call (appends and buffer replacements need none); it costs nothing unless a deferred copy is open,
        which then saves the rows' current values first, every field of them (copy-on-write, see
        :meth:`state_dict`). Watchers (:meth:`watch`) are told ``rows`` first."""
        for w in self._watchers:
            w.rows_written(rows)
        if not self._snapshots:
            return
        self._snapshots = [s for s in self._snapshots if s.save(self.data, rows)]

    def watch(self, watcher) -> None:
        """Tell ``watcher.rows_written(rows)`` of every in-place write of live rows (``rows`` [k] int64, or
        None: any row may change), before it happens: from :meth:`will_write` and :meth:`load_state_dict`.
        Appends and growth are not writes of live rows (a watcher compares ``len``)."""
        self._watchers.append(watcher)

    def track_writes(self) -> RowWrites:
        """A :class:`RowWrites` that collects, from now on, the live rows :meth:`will_write` announces (until
        it is closed): what a reader that keeps its own copy of the rows needs to refresh it (appended rows
        are the rows past the copy's length; a replaced buffer, e.g. by :meth:`load_state_dict`, is not
        announced: the owner of the map says when that happens, e.g. ``OnlineMapper.revision``)."""
        tracker = RowWrites()
        self._snapshots.append(tracker)
        return tracker

    def state_dict(self, copy: bool = True) -> dict:
        """The live rows of each field: CPU copies; or (``copy=False``) :class:`DeferredRows`, each of which
        copies its field's rows later (:meth:`DeferredRows.copy`, from any thread, while the store's writer
        goes on) exactly as they are now: until then the writer's :meth:`will_write` keeps the original of
        each row it overwrites (copy-on-write). Call it where the store's writer cannot run at the same time."""
        if not copy:
            snap = _StoreSnapshot(self)
            self._snapshots.append(snap)
            return {name: DeferredRows(snap, name) for name in self.fields}
        return {name: self[name].detach().cpu().clone() for name in self.fields}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        sizes = {state[name].shape[0] for name in self.fields}
        if len(sizes) != 1:
            raise ValueError(f"inconsistent row counts {sorted(sizes)}")
        n = sizes.pop()
        for w in self._watchers:
            w.rows_written(None)
        self.data = {}
        for name, (shape, dtype) in self.fields.items():
            t = state[name]
            if tuple(t.shape[1:]) != tuple(shape) or t.dtype != dtype:
                raise ValueError(f"{name}: got {tuple(t.shape)} {t.dtype}, expected [N, *{shape}] {dtype}")
            self.data[name] = t.to(self.device).clone()
        self.size = n


class _StoreSnapshot:
    """Rows ``[0, size)`` of a :class:`GaussianStore` as they were when :meth:`GaussianStore.state_dict`
    (``copy=False``) was called. It holds views of the store's buffers at that moment; the store's writer
    saves, before it overwrites a row of a field still to be copied, the row's value (once per row: the
    first value is the one of the snapshot). A buffer the store has replaced since (growth, a wider id
    type, a load) is no longer written, so its view needs nothing saved. Shared by the writer and the
    copying thread: ``_lock`` orders a save against the end of a field's copy."""

    def __init__(self, store: GaussianStore):
        self.size = store.size
        self.views = {name: store.data[name][: self.size] for name in store.fields}
        self.saved: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] = {name: [] for name in store.fields}
        self.covered: torch.Tensor | None = None       # [size] bool: rows saved already (every pending field)
        self.pending = set(store.fields)               # fields not copied (nor given up) yet
        self._lock = threading.Lock()

    def save(self, data: dict[str, torch.Tensor], rows: torch.Tensor | None) -> bool:
        """The writer's side: save the current values of ``rows`` (None: all) of every field still to be
        copied, before they are overwritten. Returns whether the snapshot still waits for a copy."""
        with self._lock:
            names = [n for n in self.pending   # a replaced buffer: the view's rows are never written again
                     if data[n].untyped_storage().data_ptr() == self.views[n].untyped_storage().data_ptr()]
            if names and self.size:
                device = data[names[0]].device
                if self.covered is None:
                    self.covered = torch.zeros(self.size, dtype=torch.bool, device=device)
                r = torch.arange(self.size, device=device) if rows is None else rows[rows < self.size]
                r = r[~self.covered[r]]
                if r.numel():
                    self.covered[r] = True
                    for name in names:
                        self.saved[name].append((r, data[name].index_select(0, r)))
            return bool(self.pending)

    def copy(self, name: str) -> torch.Tensor:
        """[size, *shape] CPU copy of ``name`` as it was at the snapshot (any thread; once per field)."""
        with self._lock:
            if name not in self.pending:
                raise StateError(f"the deferred rows of {name!r} were copied or released already")
        out = self.views[name].detach().to("cpu", copy=True)   # rows the writer overwrites meanwhile were saved
        with self._lock:
            self.pending.discard(name)                          # from here on the writer saves nothing of it
            saved, self.saved[name] = self.saved[name], []
            self.views.pop(name)
        for rows, values in saved:
            out[rows.cpu()] = values.cpu().to(out.dtype)
        return out

    def release(self, name: str) -> None:
        with self._lock:
            self.pending.discard(name)
            self.saved[name] = []
            self.views.pop(name, None)


class RowWrites:
    """The live rows of a :class:`GaussianStore` announced by its writer (:meth:`GaussianStore.will_write`)
    since it was opened by :meth:`GaussianStore.track_writes` or since its last :meth:`take`. Thread-safe: the store's
    writer adds, another thread may take."""

    def __init__(self) -> None:
        self._rows: list[torch.Tensor] = []
        self._all = False
        self._open = True
        self._lock = threading.Lock()

    def save(self, data: dict[str, torch.Tensor], rows: torch.Tensor | None) -> bool:
        """The store's side (``will_write``): note ``rows`` [k] int64 (None: every row); False once closed."""
        with self._lock:
            if not self._open:
                return False
            if rows is None:
                self._all, self._rows = True, []
            elif not self._all and rows.numel():
                self._rows.append(rows.detach().to("cpu", torch.int64, copy=True).reshape(-1))
            return True

    def take(self) -> torch.Tensor | None:
        """[n] int64 rows announced since the last take, in the order announced (a row may repeat); None:
        every row may have been written (``will_write(None)``). Starts the next period."""
        with self._lock:
            rows, every = self._rows, self._all
            self._rows, self._all = [], False
        if every:
            return None
        return torch.cat(rows) if rows else torch.empty(0, dtype=torch.int64)

    def close(self) -> None:
        """Stop collecting (the store drops it at its next ``will_write``)."""
        with self._lock:
            self._open, self._rows = False, []


class DeferredRows:
    """A field of a :class:`GaussianStore` in a ``state_dict(copy=False)``: its rows as they were at that
    call, copied later. :meth:`copy` gives them (once); :meth:`release` gives them up (the store's writer
    then stops saving rows for it). See :func:`copy_deferred`."""

    def __init__(self, snapshot: _StoreSnapshot, name: str):
        self._snapshot, self.name = snapshot, name
        view = snapshot.views[name]
        self.shape, self.dtype = tuple(view.shape), view.dtype

    def copy(self) -> torch.Tensor:
        """``[N, *shape]`` CPU tensor: the rows as they were at the ``state_dict(copy=False)`` call."""
        return self._snapshot.copy(self.name)

    def release(self) -> None:
        self._snapshot.release(self.name)

    def __repr__(self) -> str:
        return f"DeferredRows({self.name!r}, shape={self.shape}, dtype={self.dtype})"


def copy_deferred(state):
    """``state`` (nested dicts / lists / tuples) with every :class:`DeferredRows` replaced by its copy;
    if a copy fails, the rest are released (no open copy is left behind) and the error is raised."""
    try:
        return _resolve(state)
    except BaseException:
        release_deferred(state)
        raise


def release_deferred(state) -> None:
    """Give up every :class:`DeferredRows` still in ``state`` (those copied already are left alone)."""
    if isinstance(state, DeferredRows):
        state._snapshot.release(state.name)
    elif isinstance(state, dict):
        for v in state.values():
            release_deferred(v)
    elif isinstance(state, (list, tuple)):
        for v in state:
            release_deferred(v)


def _resolve(state):
    if isinstance(state, DeferredRows):
        return state.copy()
    if isinstance(state, dict):
        return {k: _resolve(v) for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(_resolve(v) for v in state)
    return state


@dataclass
class LocalGaussians:
    """Pixel-aligned Gaussians of one frame, N = valid pixels of the strided grid.

    Attributes:
        means: [N, 3] float32 world centres.
        colors: [N, 3] float32 RGB in [0, 1].
        scales: [N, 3] float32 std-devs along (tangent, bitangent, normal).
        quats: [N, 4] float32 wxyz, local-to-world.
        opacities: [N] float32.
        confidence: [N] float32 omega in [min_confidence, 1].
        depth: [N] float32 camera depth d_l.
        cell: [N] int64 index into the [h, w] strided grid.
        instance: [N] int64 instance id of the pixel in this frame (-1 = none).
        grid: (h, w) of the strided grid.
    """

    means: torch.Tensor
    colors: torch.Tensor
    scales: torch.Tensor
    quats: torch.Tensor
    opacities: torch.Tensor
    confidence: torch.Tensor
    depth: torch.Tensor
    cell: torch.Tensor
    instance: torch.Tensor
    grid: tuple[int, int]

    def __len__(self) -> int:
        return int(self.means.shape[0])


def strided_grid(height: int, width: int, stride: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel rows [h] and columns [w] sampled at ``stride`` (block centres, OpenCV pixel coordinates)."""
    off = stride // 2
    return torch.arange(off, height, stride), torch.arange(off, width, stride)


def grid_shape(height: int, width: int, stride: int) -> tuple[int, int]:
    """(h, w) of the strided grid of an image ``height`` x ``width`` (:func:`strided_grid`'s lengths,
    ``LocalGaussians.grid``)."""
    off = stride // 2
    return (height - off + stride - 1) // stride, (width - off + stride - 1) // stride


def _surface_normals(points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Camera-space normals [h, w, 3] from a point grid [h, w, 3] by central differences.

    At the image border the differences are one-sided (replicate padding); where a neighbour has no
    depth the normal falls back to facing the camera. Normals point towards the camera (n . p < 0).
    """
    p = points
    pad = torch.nn.functional.pad(p.permute(2, 0, 1), (1, 1, 1, 1), mode="replicate").permute(1, 2, 0)
    vpad = torch.nn.functional.pad(valid[None].float(), (1, 1, 1, 1), mode="replicate")[0] > 0
    dx = pad[1:-1, 2:] - pad[1:-1, :-2]
    dy = pad[2:, 1:-1] - pad[:-2, 1:-1]
    ok = valid & vpad[1:-1, 2:] & vpad[1:-1, :-2] & vpad[2:, 1:-1] & vpad[:-2, 1:-1]
    n = torch.cross(dx, dy, dim=-1)
    norm = n.norm(dim=-1, keepdim=True)
    ok = ok & (norm[..., 0] > 1e-12)
    view = -p / p.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    n = torch.where(ok[..., None], n / norm.clamp_min(1e-12), view)
    flip = (n * p).sum(-1, keepdim=True) > 0
    return torch.where(flip, -n, n)


def any_valid_depth(depth: torch.Tensor, config: MapConfig, backend: str = "auto") -> bool:
    """Whether any pixel of ``depth`` [H, W] float is valid (finite, in ``(depth_min, depth_max)``): the
    rule of :func:`local_gaussians`. ``backend`` "auto" takes the numba scan (it stops at the first valid
    pixel) for CPU float32 depth, torch otherwise."""
    if resolve_backend(backend, depth.device, depth.dtype == torch.float32) == "numba":
        return _gaussians_numba.any_valid_depth_numba(depth, config.depth_min, config.depth_max)
    return bool((torch.isfinite(depth) & (depth > config.depth_min) & (depth < config.depth_max)).any())


def count_valid_depth(depth: torch.Tensor, config: MapConfig, backend: str = "auto") -> int:
    """How many pixels of ``depth`` [H, W] float are valid (finite, in ``(depth_min, depth_max)``), the
    rule of :func:`local_gaussians`. ``backend`` "auto" takes the numba count (one pass, ~0.2 ms at
    640x480 against ~1.5 ms for the torch masks) for CPU float32 depth, torch otherwise."""
    if resolve_backend(backend, depth.device, depth.dtype == torch.float32) == "numba":
        return _gaussians_numba.count_valid_depth_numba(depth, config.depth_min, config.depth_max)
    return int((torch.isfinite(depth) & (depth > config.depth_min) & (depth < config.depth_max)).sum())


def local_gaussians(frame: Frame, config: MapConfig, device: torch.device | str = "cpu", backend: str = "auto",
                    depth_confidence: torch.Tensor | None = None) -> LocalGaussians:
    """Pixel-aligned local Gaussians of a frame (Sec. 3, sensor-depth variant), on ``device``.

    ``backend``: "auto" (numba when ``device`` is the CPU), "numba" (CPU only) or "torch" (the
    reference, any device). Both give the same cells in the same order; the values agree to float32
    rounding. See :func:`local_gaussians_torch` for the rules. ``depth_confidence`` ([H, W] float32 in
    [0, 1], from the map's depth source; None = 1 everywhere) multiplies omega per pixel before the
    ``min_confidence`` clamp; pixels of confidence 0 give no Gaussian.
    """
    job = LocalGaussiansJob(frame, config, device, backend, depth_confidence)
    job.work()
    return job.result()


class LocalGaussiansJob:
    """:func:`local_gaussians` (same arguments, same result bit for bit) as a job that a second thread
    may help with: every thread that calls :meth:`work` takes pieces of the grid's rows until none is
    left (numba; the torch backend does it all in :meth:`result`); :meth:`result`, once every
    :meth:`work` has returned, gives the :class:`LocalGaussians`. Raises :class:`FrameError` at
    construction (a frame without depth)."""

    def __init__(self, frame: Frame, config: MapConfig, device: torch.device | str = "cpu", backend: str = "auto",
                 depth_confidence: torch.Tensor | None = None):
        self.device = torch.device(device)
        if frame.depth is None:
            raise FrameError("depth", "missing: local Gaussians need the frame's (estimated) depth")
        if depth_confidence is not None:  # a pixel nobody trusts is a hole
            frame = frame.with_depth(frame.depth.masked_fill(depth_confidence.cpu() <= 0, 0.0))
        self.frame, self.config, self.depth_confidence = frame, config, depth_confidence
        which = resolve_backend(backend, self.device, frame.depth.dtype == torch.float32)
        self._job = _gaussians_numba.LocalJob(frame, config) if which == "numba" else None

    def work(self) -> None:
        """Take pieces of the work until none is left (any thread; nothing for the torch backend)."""
        if self._job is not None:
            self._job.work()

    def result(self) -> LocalGaussians:
        frame, config, depth_confidence = self.frame, self.config, self.depth_confidence
        if self._job is not None:
            local = LocalGaussians(**self._job.result())
        else:
            local = local_gaussians_torch(frame, config, self.device)
        if depth_confidence is not None and len(local):
            rows, cols = strided_grid(frame.height, frame.width, config.stride)
            grid = depth_confidence.to(local.confidence.device)[rows.to(local.confidence.device)][:, cols.to(local.confidence.device)]
            w = grid.reshape(-1).index_select(0, local.cell.to(grid.device))
            local.confidence = (local.confidence * w).clamp(config.min_confidence, 1.0).contiguous()
        return local


def local_gaussians_torch(frame: Frame, config: MapConfig, device: torch.device) -> LocalGaussians:
    """Pixel-aligned local Gaussians of a frame (Sec. 3, sensor-depth variant); the torch reference.

    - centres: the depth of every ``stride``-th pixel unprojected and moved to world space;
    - colour: the mean RGB of the pixel's ``stride x stride`` block;
    - scale: in-plane std-dev = 0.5 * pixel footprint (``stride * depth / focal``), normal
      std-dev = ``thickness_ratio`` x that, at least the sensor noise ``a + b d^2`` (``depth_noise``):
      disks that tile the surface, as thick as the depth is uncertain;
    - orientation: disk normal = surface normal from depth (central differences);
    - opacity: ``config.opacity``;
    - confidence omega = |cos(angle between normal and view ray)| / (1 + (d / confidence_depth)^2),
      clamped to [min_confidence, 1]: grazing views and far depth (Kinect noise grows ~d^2) count less.

    FreeSplat++ predicts latents, opacity, scale and colour with a CNN and fuses latents with a GRU;
    neither network is available offline, so these decoded attributes are built from the sensor
    directly and fused by the same confidence weighting as the centres (eq. 2a).
    """
    s = config.stride
    H, W = frame.height, frame.width
    rows, cols = strided_grid(H, W, s)
    h, w = len(rows), len(cols)
    depth_full = frame.depth.to(device)
    d = depth_full[rows.to(device)][:, cols.to(device)]  # [h, w]
    valid = torch.isfinite(d) & (d > config.depth_min) & (d < config.depth_max)
    d = torch.where(valid, d, torch.zeros_like(d))

    K = frame.intrinsics
    u = cols.to(device, torch.float32)[None, :].expand(h, w)
    v = rows.to(device, torch.float32)[:, None].expand(h, w)
    pts = torch.stack([(u - K.cx) / K.fx * d, (v - K.cy) / K.fy * d, d], -1)  # [h, w, 3] camera
    normals = _surface_normals(pts, valid)  # [h, w, 3]

    # Mean colour over each stride x stride block (crop to whole blocks, then pad back to the grid).
    rgb = frame.rgb.to(device).permute(2, 0, 1)[None].float() / 255.0
    pooled = torch.nn.functional.avg_pool2d(rgb, s, s, ceil_mode=True)[0].permute(1, 2, 0)[:h, :w]

    flat = valid.reshape(-1)
    cell = torch.nonzero(flat).squeeze(1)
    p_cam = pts.reshape(-1, 3)[cell]
    n_cam = normals.reshape(-1, 3)[cell]
    dl = d.reshape(-1)[cell]
    colors = pooled.reshape(-1, 3)[cell]

    pose = frame.pose.to(device, torch.float32)
    R, t = pose[:3, :3], pose[:3, 3]
    means = p_cam @ R.T + t

    # Disk orientation: the local z axis along the surface normal (disks are isotropic in-plane, so
    # the shortest rotation from +z is enough), then the camera-to-world rotation.
    q_pose = quaternion_from_matrix(R[None])  # [1, 4]
    quats = quaternion_multiply(q_pose, quaternion_z_to(-n_cam))

    focal = 0.5 * (K.fx + K.fy)
    footprint = 0.5 * s * dl / focal  # [N]
    a, b = config.depth_noise
    thickness = torch.maximum(footprint * config.thickness_ratio, a + b * dl * dl)
    scales = torch.stack([footprint, footprint, thickness], -1)

    view = -p_cam / p_cam.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    cos = (n_cam * view).sum(-1).abs()
    omega = cos / (1.0 + (dl / config.confidence_depth) ** 2)
    omega = omega.clamp(config.min_confidence, 1.0)

    if frame.instance_ids is not None:
        ids = frame.instance_ids.to(device)[rows.to(device)][:, cols.to(device)].reshape(-1)[cell]
    else:
        ids = torch.full_like(cell, -1)

    return LocalGaussians(
        means=means.contiguous(),
        colors=colors.contiguous(),
        scales=scales.contiguous(),
        quats=quats.contiguous(),
        opacities=torch.full_like(dl, config.opacity),
        confidence=omega.contiguous(),
        depth=dl.contiguous(),
        cell=cell,
        instance=ids,
        grid=(h, w),
    )
