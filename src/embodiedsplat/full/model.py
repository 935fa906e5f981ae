"""The full variant's networks (Sec. 4.2 "Geometry-aware 3D Semantic Features", supp. A) and their checkpoint.

Per keyframe (:meth:`Geometry3DModel.local_features`):

1. latents ``g = f + proj(s)`` per local Gaussian. There is no FreeSplat++ latent ``f`` here (no
   pretrained feed-forward 3DGS is available), so ``f`` is an MLP of what the engine has per
   Gaussian: colour, camera-space surface normal, confidence omega and depth (:func:`gaussian_inputs`);
   local geometry descriptors come from the sparse U-Net itself, which sees the voxel structure.
   ``s`` is the Gaussian's 2D feature (its instance's codebook feature, 0 without an instance);
2. ``g`` averaged per voxel (``voxel_size``), the sparse U-Net with the memory adapter, and a head
   on [voxel feature, own g] -> ``g_hat`` [N, D^s = 64];

then :meth:`fuse` (a GRU cell: ``GRU(g_hat_l, g_hat_g)``, eq. 2c style) for fused pairs and
:meth:`decode` (the MLP decoder D_sem) into the text-embedding space.

A checkpoint is a ``torch.save`` dict: ``format``, ``version``, ``spec`` (:class:`ModelSpec` as a
dict), ``spaces`` (embedding spaces it was trained on), ``state_dict`` and free-form ``meta``.
:func:`load_checkpoint` raises :class:`~embodiedsplat.errors.CheckpointError` on anything else.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import torch
from torch import nn

from ..errors import CheckpointError
from .sparse_conv import SparseVoxels, scatter_mean, voxelize
from .unet import SparseUNet

CHECKPOINT_FORMAT = "embodiedsplat-full3d"
CHECKPOINT_VERSION = 2
"""2: the linear skip from s to g_hat (``Geometry3DModel.skip``) and :class:`FusionGRU`."""
DEFAULT_CHECKPOINT = "full3d-minilm.pt"
"""The shipped weights (package data, ``embodiedsplat/full/weights/``)."""

INPUT_DIM = 8
"""Per-Gaussian raw inputs of f: RGB - 0.5 (3), camera-space normal (3), confidence (1), depth / 4 m (1)."""


@dataclass(frozen=True)
class ModelSpec:
    """Shape of the full variant's networks (saved in the checkpoint, checked on load)."""

    text_dim: int = 384
    """D of the 2D features / text embeddings (MiniLM here; 512 / 768 for CLIP)."""
    latent_dim: int = 32
    """D of the latents g."""
    out_dim: int = 64
    """D^s of the stored 3D features (the paper's 64)."""
    channels: tuple[int, int, int] = (16, 32, 64)
    voxel_size: float = 0.08
    decoder_hidden: int = 128

    def to_dict(self) -> dict:
        return dataclasses.asdict(self) | {"channels": list(self.channels)}

    @classmethod
    def from_dict(cls, d: dict) -> ModelSpec:
        known = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(d, dict) or set(d) != known:
            raise CheckpointError("spec", f"got keys {sorted(d) if isinstance(d, dict) else d!r}, expected {sorted(known)}")
        return cls(**(d | {"channels": tuple(d["channels"])}))


def gaussian_inputs(colors: torch.Tensor, quats: torch.Tensor, confidence: torch.Tensor, depth: torch.Tensor,
                    pose: torch.Tensor) -> torch.Tensor:
    """The raw inputs of f per local Gaussian -> [N, INPUT_DIM] float32.

    Args:
        colors: [N, 3] float32 RGB in [0, 1]; quats: [N, 4] float32 wxyz local-to-world (the disk
            normal is the local z axis); confidence: [N] float32; depth: [N] float32 metres;
        pose: [4, 4] camera-to-world (the normal is expressed in the camera: the world frame has
            no fixed convention across datasets).
    """
    w, x, y, z = quats.unbind(1)
    n_world = torch.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], 1)
    n_cam = n_world @ pose[:3, :3].to(n_world)
    return torch.cat([colors - 0.5, n_cam, confidence[:, None], depth[:, None] / 4.0], 1)


class FusionGRU(nn.Module):
    """A GRU cell with a linear candidate for fusing 3D features (eq. 2c style): [P, D] x [P, D] -> [P, D].

    ``z = sigmoid(W_z [x, h])``, ``r = sigmoid(W_r [x, h])``, ``n = W_n x + r * (U_n h)``,
    ``h' = (1 - z) * n + z * h``. Unlike ``nn.GRUCell`` the candidate has no tanh (the features are
    not bounded) and it starts as the running mean ``h' = (x + h) / 2`` (``W_n = I``, ``U_n = 0``,
    ``z = 1/2``), so a map fused by an untrained (or briefly trained) cell keeps its features instead
    of scrambling them; training learns the gates.
    """

    def __init__(self, dim: int):
        super().__init__()
        self.gates = nn.Linear(2 * dim, 2 * dim)
        self.cand_x, self.cand_h = nn.Linear(dim, dim), nn.Linear(dim, dim, bias=False)
        for lin in (self.gates, self.cand_h):
            nn.init.zeros_(lin.weight)
        nn.init.zeros_(self.gates.bias)
        nn.init.eye_(self.cand_x.weight)
        nn.init.zeros_(self.cand_x.bias)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        z, r = torch.sigmoid(self.gates(torch.cat([x, h], 1))).chunk(2, dim=1)
        n = self.cand_x(x) + r * self.cand_h(h)
        return (1 - z) * n + z * h


class Geometry3DModel(nn.Module):
    """f-encoder, proj, sparse U-Net + memory adapter, head, fusion GRU and decoder D_sem."""

    def __init__(self, spec: ModelSpec | None = None):
        super().__init__()
        self.spec = spec = spec or ModelSpec()
        L = spec.latent_dim
        self.f_encoder = nn.Sequential(nn.Linear(INPUT_DIM, L), nn.ReLU(), nn.Linear(L, L))
        self.proj = nn.Linear(spec.text_dim, L)
        self.unet = SparseUNet(L, spec.channels, spec.out_dim, spec.out_dim)
        self.head = nn.Sequential(nn.Linear(spec.out_dim + L, spec.out_dim), nn.ReLU(), nn.Linear(spec.out_dim, spec.out_dim))
        # a linear skip from the 2D feature s to g_hat: the network starts from (and learns) a near
        # copy of the local 2D feature and the U-Net / head add the geometric context to it
        self.skip = nn.Linear(spec.text_dim, spec.out_dim)
        self.gru = FusionGRU(spec.out_dim)
        self.decoder = nn.Sequential(nn.Linear(spec.out_dim, spec.decoder_hidden), nn.ReLU(),
                                     nn.Linear(spec.decoder_hidden, spec.text_dim))
        # the mean unit 2D feature of the training data: D_sem predicts the offset from it (the text
        # space is anisotropic: in MiniLM the mean alone has cosine ~0.77 with a typical target)
        self.register_buffer("target_mean", torch.zeros(spec.text_dim))

    def local_features(self, means: torch.Tensor, raw: torch.Tensor, entry: torch.Tensor, codebook: torch.Tensor,
                       memory: tuple[torch.Tensor, torch.Tensor] | None = None,
                       rows: torch.Tensor | None = None) -> torch.Tensor:
        """3D features g_hat_l of one keyframe's local Gaussians.

        Args:
            means: [N, 3] float32 world centres; raw: [N, INPUT_DIM] (:func:`gaussian_inputs`);
            entry: [N] int64 codebook ids of the Gaussians' instances (-1 = none: s = 0);
            codebook: [K, text_dim] float32: s = codebook[entry]. proj and skip are linear, so
                proj(s) and skip(s) are gathered from their values on the codebook (K rows, not N);
            memory: (centres [G, 3], stored 3D features [G, out_dim]) of the previous map, or None
                (no adapter: stage 1 of training);
            rows: optional [R] int64: only these Gaussians' features (training: a sample of rows;
                the U-Net still sees every voxel).

        Returns: [N, out_dim] (or [R, out_dim]) float32.
        """
        if means.shape[0] == 0:
            return means.new_zeros((0, self.spec.out_dim))
        L = self.spec.latent_dim
        w = torch.cat([self.proj.weight, self.skip.weight], 0)  # [L + out_dim, text_dim]
        b = torch.cat([self.proj.bias, self.skip.bias], 0)[None]
        if codebook.shape[0]:
            pc = torch.cat([codebook.to(b.dtype) @ w.T + b, b], 0)  # [K + 1, L + out_dim]; row K: s = 0
            ps = pc[torch.where(entry < 0, codebook.shape[0], entry)]
        else:
            ps = b.expand(means.shape[0], -1)
        g = self.f_encoder(raw) + ps[:, :L]
        coords, inv = voxelize(means, self.spec.voxel_size)
        vox = SparseVoxels(coords, scatter_mean(g, inv, coords.shape[0]))
        mem = None
        if memory is not None and memory[0].shape[0]:
            mem_means, mem_feats = memory
            # only the map Gaussians near this keyframe can share a voxel with it (4 coarse voxels of slack)
            lo, hi = means.min(0).values, means.max(0).values
            pad = 4 * 4 * self.spec.voxel_size
            near = ((mem_means >= lo - pad) & (mem_means <= hi + pad)).all(1)
            mm = mem_means[near]
            mem = (torch.floor(mm / self.spec.voxel_size).to(torch.int64), mem_feats[near].to(g.dtype))
        v = self.unet(vox, mem)
        if rows is not None:
            inv, g, ps = inv[rows], g[rows], ps[rows]
        return self.head(torch.cat([v[inv], g], 1)) + ps[:, L:]

    @torch.no_grad()
    def init_linear_path(self, feats: torch.Tensor) -> int:
        """Data-dependent initialisation from unlabelled 2D features ``feats`` [K, text_dim] (unit rows):
        the skip, the decoder and the head start as a linear auto-encoder of ``feats - target_mean``
        on its top principal directions, so that at step 0 ``D_sem(g_hat)`` is already the local 2D
        feature projected on them (the networks then learn the geometric context on top).

        ``skip(s) = V (s - mu)``; the decoder's first ``2k`` hidden units are ``relu(+h), relu(-h)`` and
        its output ``V^T (relu(h) - relu(-h)) = V^T h``; the head's last layer starts at zero.
        Returns k, the number of principal directions (min of out_dim, decoder_hidden // 2, rank).
        """
        mu = self.target_mean
        x = feats.float() - mu
        k = min(self.spec.out_dim, self.spec.decoder_hidden // 2, x.shape[0], x.shape[1])
        if k == 0:
            return 0
        V = torch.linalg.svd(x, full_matrices=False).Vh[:k]  # [k, text_dim]
        self.skip.weight.zero_()
        self.skip.weight[:k] = V
        self.skip.bias.copy_(-(self.skip.weight @ mu))
        lin1, lin2 = self.decoder[0], self.decoder[2]
        eye = torch.eye(self.spec.out_dim)[:k]
        lin1.weight[:k], lin1.weight[k:2 * k] = eye, -eye
        lin1.bias[:2 * k] = 0.0
        lin2.weight.zero_()
        lin2.weight[:, :k], lin2.weight[:, k:2 * k] = V.T, -V.T
        lin2.bias.zero_()
        nn.init.zeros_(self.head[2].weight)
        nn.init.zeros_(self.head[2].bias)
        return k

    def fuse(self, local: torch.Tensor, global_: torch.Tensor) -> torch.Tensor:
        """GRU(g_hat_l, g_hat_g) for fused pairs: [P, out_dim] x [P, out_dim] -> [P, out_dim] float32."""
        return self.gru(local.float(), global_.float())

    def decode(self, feats: torch.Tensor) -> torch.Tensor:
        """D_sem: [M, out_dim] -> [M, text_dim] float32: ``mu + rho * unit(MLP(feats))``.

        ``mu`` = ``target_mean``, ``rho = sqrt(1 - |mu|^2)``: a unit target t has ``|t - mu|`` ~ rho,
        so the MLP only chooses the direction of the offset from the mean (what the centred training
        loss fits) and the result has a target's geometry (norm ~1, cosine ~|mu| with the mean).
        """
        mu = self.target_mean
        rho = (1.0 - (mu * mu).sum()).clamp_min(0.0).sqrt()
        return mu + rho * torch.nn.functional.normalize(self.decoder(feats.float()), dim=1)


def save_checkpoint(model: Geometry3DModel, path: str | Path, spaces: list[str], meta: dict | None = None) -> None:
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "spec": model.spec.to_dict(),
                "spaces": list(spaces), "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "meta": meta or {}}, str(path))


def default_checkpoint_path() -> Path:
    return Path(str(resources.files("embodiedsplat.full") / "weights" / DEFAULT_CHECKPOINT))


def load_checkpoint(path: str | Path | None = None, device: str | torch.device = "cpu") -> tuple[Geometry3DModel, dict]:
    """The model of a checkpoint (eval mode, on ``device``) and the checkpoint's ``spaces`` / ``meta`` / ``sha256``.

    ``path`` None: the shipped weights. Raises :class:`CheckpointError` when the file is missing,
    unreadable, of another format / version, or its weights do not fit its spec.
    """
    p = default_checkpoint_path() if path is None else Path(path)
    if not p.is_file():
        raise CheckpointError("checkpoint", f"no checkpoint file at {str(p)!r}")
    blob = p.read_bytes()
    try:
        import io

        ck = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 (torch raises many kinds on a corrupt file)
        raise CheckpointError("checkpoint", f"{str(p)!r} is not a readable torch checkpoint ({type(exc).__name__})") from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError("checkpoint", f"{str(p)!r} is not an {CHECKPOINT_FORMAT} checkpoint")
    if ck.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError("checkpoint", f"{str(p)!r} has version {ck.get('version')!r}, expected {CHECKPOINT_VERSION}")
    spec = ModelSpec.from_dict(ck.get("spec"))
    model = Geometry3DModel(spec)
    try:
        model.load_state_dict(ck["state_dict"], strict=True)
    except (KeyError, RuntimeError) as exc:
        raise CheckpointError("checkpoint", f"{str(p)!r}: weights do not match the spec ({str(exc).splitlines()[0]})") from None
    spaces = ck.get("spaces")
    if not (isinstance(spaces, list) and spaces and all(isinstance(s, str) for s in spaces)):
        raise CheckpointError("checkpoint", f"{str(p)!r}: 'spaces' must be a non-empty list of names")
    model.eval().requires_grad_(False)
    return model.to(device), {"spaces": spaces, "meta": ck.get("meta", {}), "sha256": hashlib.sha256(blob).hexdigest()}
