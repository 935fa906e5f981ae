"""Self-supervised training of the full variant's networks on streams (Sec. 4.2 "Training", supp. A).

Loss (the paper's eq.): ``1 - cos(s_g, D_sem(g_hat_g))`` over the map's Gaussians that have 2D
semantics, where the target ``s_g`` is the fused 2D feature recovered from the sparse coefficient
field (eq. 4: the weight-normalised sum of codebook entries) of a map built from the same
keyframes. No labels are used.

Data: each stream is mapped once by the fast variant (no gradients), recording per keyframe the
local Gaussians' inputs, their codebook ids, the pairs with the map and the map's centres before the
keyframe (:func:`record_stream`); training replays the recording with the networks in the loop
(:func:`replay`): local features, GRU fusion of the pairs, appends, exactly as
:class:`~embodiedsplat.full.field.Feature3DField` does at inference, but in float32 with gradients.

Two stages, as in the paper: (1) single-view warm-up without the adapter (each keyframe alone, its
own 2D features as the target); (2) windows of ``window`` consecutive keyframes with the memory
adapter (zero-initialised, so stage 2 starts where stage 1 ended), the target being the window's
fused 2D field. Adam with cosine decay; the learning rate is higher than the paper's 1e-4 because
the budget is minutes of CPU, not days of GPU.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F

from ..config import MapConfig
from ..errors import ConfigError
from ..fusion import unpaired_in_morton_order
from .model import Geometry3DModel, ModelSpec, gaussian_inputs, save_checkpoint


@dataclass
class KeyframeRecord:
    """One keyframe of a recorded stream (CPU tensors)."""

    means: torch.Tensor  # [N, 3] float32 local centres
    raw: torch.Tensor  # [N, INPUT_DIM] float32 inputs of f
    entry: torch.Tensor  # [N] int64 codebook ids (-1 = none)
    li: torch.Tensor  # [P] int64 local rows of the pairs
    gi: torch.Tensor  # [P] int64 map rows of the pairs
    map_means: torch.Tensor  # [M_prev, 3] float32 map centres before the keyframe (the adapter's memory)
    new: torch.Tensor  # [N - P] int64 local rows the map appends, in its order (fusion.unpaired_in_morton_order)


@dataclass
class RecordedStream:
    keyframes: list[KeyframeRecord]
    codebook: torch.Tensor  # [K, D] float32 unit rows
    targets: torch.Tensor  # [M, D] float32 fused 2D features of the final map (eq. 4), 0 rows: none
    space: str | None
    name: str = ""


class _Recorder:
    """A field-shaped observer the mapper calls ``prepare`` on; it records and stores nothing itself."""

    state_key = "recorder"

    def __init__(self):
        self.keyframes: list[KeyframeRecord] = []

    def __len__(self) -> int:
        return 0

    def prepare(self, local, entry, li, gi, map_means, pose) -> None:
        raw = gaussian_inputs(local.colors, local.quats, local.confidence, local.depth, pose)
        self.keyframes.append(KeyframeRecord(local.means.cpu().clone(), raw.cpu(), entry.cpu().clone(),
                                             li.cpu().clone(), gi.cpu().clone(), map_means.cpu().clone(),
                                             unpaired_in_morton_order(local, li).cpu()))

    def append(self, entry, confidence) -> None:
        pass

    def fuse_pairs(self, gi, entry, wl, wg) -> None:
        pass


def fused_2d_targets(sem_idx: torch.Tensor, sem_w: torch.Tensor, codebook: torch.Tensor) -> torch.Tensor:
    """Eq. 4: s_g = sum_j Omega(j) C(I(j)) / sum_j Omega(j) -> [M, D] float32 (0 rows: no live slot)."""
    w = sem_w.float()
    out = torch.zeros((sem_idx.shape[0], codebook.shape[1]))
    if codebook.shape[0] == 0:
        return out
    for j in range(sem_idx.shape[1]):  # one slot at a time: never an [M, L-1, D] temporary
        out += w[:, j:j + 1] * codebook[sem_idx[:, j].long()]
    return out / w.sum(1, keepdim=True).clamp_min(1e-12)


def record_stream(frames, config: MapConfig | None = None, name: str = "") -> RecordedStream:
    """Map perceived ``frames`` (Frames carrying perception) with the fast variant and record them."""
    from ..mapper import OnlineMapper

    config = (config or MapConfig()).replace(variant="fast", device="cpu")
    mapper = OnlineMapper(config)
    rec = _Recorder()
    mapper.fields.append(rec)  # after the 2D fields; only prepare() matters
    for f in frames:
        mapper.add_frame(f)
    mapper.fields.remove(rec)
    cb = mapper.codebook.features.float().cpu() if len(mapper.codebook) else torch.zeros((0, 0))
    targets = fused_2d_targets(mapper.sparse.sem_idx.cpu(), mapper.sparse.sem_w.cpu(), cb)
    return RecordedStream(rec.keyframes, cb, targets, mapper.codebook.space, name)


def _local_2d(entry: torch.Tensor, codebook: torch.Tensor) -> torch.Tensor:
    return codebook[entry.clamp_min(0)] * (entry >= 0)[:, None]


def replay(model: Geometry3DModel, stream: RecordedStream, keyframes: list[KeyframeRecord], use_adapter: bool) -> torch.Tensor:
    """The 3D field of a map built from ``keyframes`` (the field's rules, float32, differentiable) -> [M, D^s]."""
    G = torch.zeros((0, model.spec.out_dim))
    for k in keyframes:
        memory = (k.map_means, G) if use_adapter and G.shape[0] else None
        gl = model.local_features(k.means, k.raw, k.entry, stream.codebook, memory)
        if k.li.numel():
            G = G.index_copy(0, k.gi, model.fuse(gl.index_select(0, k.li), G.index_select(0, k.gi)))
        G = torch.cat([G, gl.index_select(0, k.new)], 0)   # appended in the map's order
    return G


def _sample_rows(n: int, k: int, gen: torch.Generator) -> torch.Tensor | None:
    """``k`` distinct rows of ``n`` (None: all of them)."""
    return None if n <= k else torch.randperm(n, generator=gen)[:k]


def _drop_instances(entry: torch.Tensor, p: float, gen: torch.Generator) -> torch.Tensor:
    """``entry`` [N] with each instance (codebook id) set to -1 with probability ``p``."""
    if p <= 0 or entry.numel() == 0 or int(entry.max()) < 0:
        return entry
    ids = torch.unique(entry[entry >= 0])
    gone = ids[torch.rand(ids.shape[0], generator=gen) < p]
    return torch.where(torch.isin(entry, gone), -1, entry)


def _drop_patches(means: torch.Tensor, entry: torch.Tensor, cell: float, p: float, gen: torch.Generator) -> torch.Tensor:
    """``entry`` [N] set to -1 for the Gaussians of each ``cell``-metre cell with probability ``p``."""
    if p <= 0 or entry.numel() == 0:
        return entry
    _, inv = torch.unique(torch.floor(means / cell).to(torch.int64), dim=0, return_inverse=True)
    gone = torch.rand(int(inv.max()) + 1, generator=gen) < p
    return torch.where(gone[inv], -1, entry)


def cosine_loss(model: Geometry3DModel, G: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean of 1 - cos(s_g - mu, D_sem(g_hat_g) - mu) over rows with a target, mu = ``model.target_mean``.

    The paper's loss is 1 - cos(s_g, D_sem(g_hat_g)); centring both sides on the training mean
    (a fixed vector) keeps its minimiser (D_sem(g_hat) = s) but removes the shared component that
    dominates an anisotropic text space: uncentred, predicting the mean already scores ~0.23 here and
    short CPU training stopped there (3D mIoU 14 on the benchmark); centred, the mean scores 1.
    """
    has = targets.abs().sum(1) > 0
    if not bool(has.any()):
        return G.sum() * 0.0
    mu = model.target_mean
    t = F.normalize(targets[has], dim=1) - mu
    return (1.0 - F.cosine_similarity(model.decode(G[has]) - mu, t, dim=1)).mean()


def target_mean(streams: list[RecordedStream]) -> torch.Tensor:
    """Mean of the unit fused 2D targets of ``streams`` (every Gaussian with a target counts once)."""
    rows = [F.normalize(s.targets[s.targets.abs().sum(1) > 0], dim=1) for s in streams]
    rows = [r for r in rows if r.shape[0]]
    if not rows:
        return torch.zeros(streams[0].targets.shape[1] if streams else 0)
    return torch.cat(rows).mean(0)


@dataclass
class TrainConfig:
    """Settings of :func:`train` (all recorded beside the weights)."""

    seed: int = 0
    stage1_steps: int = 150
    stage2_steps: int = 40
    window: int = 8
    """Keyframes per stage-2 stream (the paper: 8-10)."""
    lr: float = 2e-3
    stage2_lr: float = 5e-4
    batch: int = 4
    """Keyframes per stage-1 step (their losses are averaged)."""
    rows: int = 1024
    """Gaussians per keyframe (stage 1) or per window (stage 2) in the loss, sampled at random (the
    U-Net still sees every voxel; the [rows, D] decoder and loss dominate the cost otherwise)."""
    drop: float = 0.1
    """Stage-1 masking: each instance of a keyframe loses its 2D feature (s = 0 in the input, the
    target kept) with this probability, so the networks learn to fill in from neighbours and geometry."""
    patch_drop: float = 0.3
    """Stage-1 masking of space: each ``patch`` cell (metres) of a keyframe loses its Gaussians' 2D
    features with this probability (the holes partial masks leave; filled from the rest of the object)."""
    patch: float = 0.32
    threads: int = 0
    """torch threads (0 = leave as is)."""
    linear_init: bool = True
    """Start the skip / decoder as a linear auto-encoder of the training codebooks
    (:meth:`Geometry3DModel.init_linear_path`): D_sem(g_hat) is the local 2D feature from step 0."""
    spec: dict = field(default_factory=lambda: ModelSpec().to_dict())

    def __post_init__(self) -> None:
        for name in ("stage1_steps", "stage2_steps"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 0):
                raise ConfigError(name, f"got {getattr(self, name)!r}, expected an integer >= 0")
        for name in ("batch", "rows"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ConfigError(name, f"got {getattr(self, name)!r}, expected an integer >= 1")
        for name in ("drop", "patch_drop"):
            if not (isinstance(getattr(self, name), (int, float)) and 0 <= getattr(self, name) < 1):
                raise ConfigError(name, f"got {getattr(self, name)!r}, expected a number in [0, 1)")
        if not (isinstance(self.patch, (int, float)) and self.patch > 0):
            raise ConfigError("patch", f"got {self.patch!r}, expected a number > 0 (metres)")
        if not (isinstance(self.window, int) and self.window >= 2):
            raise ConfigError("window", f"got {self.window!r}, expected an integer >= 2")


def train(streams: list[RecordedStream], config: TrainConfig, windows: list[RecordedStream] | None = None,
          progress=None) -> tuple[Geometry3DModel, dict]:
    """Train from recorded data; returns the model and the loss curve ``{"stage1": [...], "stage2": [...]}``.

    Args:
        streams: single-view data for stage 1 (every keyframe of every stream is one sample; its target
            is its own 2D features).
        windows: stage-2 samples, each a recorded stream of ``config.window`` consecutive keyframes
            (mapped from an empty map, so its target is the window's fused field). Default: none.
        progress: optional callable(stage, step, total, loss) (the CLI's progress bar).
    """
    if config.threads:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    model = Geometry3DModel(ModelSpec.from_dict(config.spec))
    if streams:
        model.target_mean.copy_(target_mean(streams))
        books = [s.codebook for s in streams if s.codebook.shape[0]]
        if config.linear_init and books:
            model.init_linear_path(torch.cat(books))
    model.train()
    curve: dict = {"stage1": [], "stage2": []}
    singles = [(s, k) for s in streams for k in s.keyframes]

    def run_stage(name, steps, lr, params, sample):
        if steps == 0:
            return
        opt = torch.optim.Adam(params, lr=lr)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 0.5 * (1 + math.cos(math.pi * i / steps)))
        for step in range(steps):
            loss = sample(step)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            sched.step()
            curve[name].append(float(loss.detach()))
            if progress is not None:
                progress(name, step + 1, steps, curve[name][-1])

    # stage 1: one keyframe at a time, no adapter; its own 2D features are the target (T = 1)
    adapter_params = list(model.unet.adapter1.parameters()) + list(model.unet.adapter2.parameters())
    adapter_ids = {id(p) for p in adapter_params}
    base_params = [p for p in model.parameters() if id(p) not in adapter_ids]

    def single(step):
        losses = []
        for _ in range(config.batch):
            s, k = singles[int(torch.randint(len(singles), (1,), generator=gen))]
            rows = _sample_rows(k.means.shape[0], config.rows, gen)
            entry_in = _drop_patches(k.means, _drop_instances(k.entry, config.drop, gen), config.patch, config.patch_drop, gen)
            gl = model.local_features(k.means, k.raw, entry_in, s.codebook, None, rows=rows)
            target = _local_2d(k.entry if rows is None else k.entry[rows], s.codebook)
            losses.append(cosine_loss(model, gl, target))
        return torch.stack(losses).mean()

    if singles:
        run_stage("stage1", config.stage1_steps, config.lr, base_params, single)

    # stage 2: windows of consecutive keyframes with the memory adapter and the GRU
    def windowed(step):
        w = windows[int(torch.randint(len(windows), (1,), generator=gen))]
        G = replay(model, w, w.keyframes, use_adapter=True)
        rows = _sample_rows(G.shape[0], config.rows * config.batch, gen)
        if rows is None:
            return cosine_loss(model, G, w.targets)
        return cosine_loss(model, G[rows], w.targets[rows])

    if windows:
        run_stage("stage2", config.stage2_steps, config.stage2_lr, list(model.parameters()), windowed)
    model.eval().requires_grad_(False)
    return model, curve


def record_windows(frames: list, window: int, config: MapConfig | None = None, name: str = "",
                   stride_windows: int | None = None) -> list[RecordedStream]:
    """Stage-2 samples: the keyframes of ``frames`` cut into windows of ``window`` consecutive
    keyframes, each mapped from an empty map (so each window's target is its own fused field).

    ``frames`` are perceived frames; keyframe selection runs once over the whole stream first.
    """
    from ..keyframes import KeyframeSelector

    config = config or MapConfig()
    sel = KeyframeSelector(config.keyframe_distance, config.warmup_frames)
    keys = []
    for f in frames:
        k = sel.is_keyframe(f.pose)
        sel.commit(f.pose, k)
        if k:
            keys.append(f)
    step = stride_windows or window
    out = []
    for a in range(0, max(len(keys) - window + 1, 0), step):
        # every frame of a window is a keyframe already: map them all (keyframe_distance ~ 0)
        out.append(record_stream(keys[a:a + window], config.replace(keyframe_distance=1e-9), f"{name}[{a}:{a + window}]"))
    return out


def write_curve(curve: dict, out_dir: Path, meta: dict) -> tuple[Path, Path]:
    """The loss curve as JSON and PNG."""
    out_dir.mkdir(parents=True, exist_ok=True)
    jp = out_dir / "loss_curve.json"
    jp.write_text(json.dumps({"curve": curve, **meta}, indent=1))
    pp = out_dir / "loss_curve.png"
    plot_curve(curve, pp)
    return jp, pp


def plot_curve(curve: dict, path: Path, size: tuple[int, int] = (640, 320)) -> None:
    """A line plot of both stages' losses (Pillow; stage 1 blue, stage 2 orange, the y range of the data)."""
    from PIL import Image, ImageDraw

    W, H = size
    pad = 40
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    ys = curve["stage1"] + curve["stage2"]
    d.rectangle([pad, 10, W - 10, H - pad], outline="black")
    d.text((pad, H - pad + 8), "step", fill="black")
    d.text((4, 4), "1 - cos(s, D_sem(g_hat)); blue: stage 1, orange: stage 2", fill="black")
    if not ys:
        img.save(path)
        return
    lo, hi = min(ys), max(ys)
    hi = hi if hi > lo else lo + 1e-6
    d.text((2, 12), f"{hi:.3f}", fill="black")
    d.text((2, H - pad - 10), f"{lo:.3f}", fill="black")
    n = max(len(ys) - 1, 1)

    def xy(i, y):
        return pad + (W - 10 - pad) * i / n, 10 + (H - pad - 10) * (hi - y) / (hi - lo)

    n1 = len(curve["stage1"])
    for i in range(1, len(ys)):
        d.line([xy(i - 1, ys[i - 1]), xy(i, ys[i])], fill=(31, 119, 180) if i < n1 else (255, 127, 14), width=2)
    img.save(path)


def train_config_dict(tc: TrainConfig) -> dict:
    return asdict(tc)


__all__ = ["KeyframeRecord", "RecordedStream", "TrainConfig", "cosine_loss", "fused_2d_targets", "record_stream",
           "record_windows", "replay", "save_checkpoint", "train", "write_curve"]
