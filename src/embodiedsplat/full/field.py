"""The full variant's 3D feature field: g_hat per Gaussian (D^s = 64, float16), fused with a GRU.

It follows :class:`~embodiedsplat.fields.SemanticField` and adds two hooks the mapper calls on
fields that have them:

* ``check_frame(frame)``: before the map changes (the checkpoint must fit the frame's features);
* ``prepare(local, entry, li, gi, map_means)``: after pairing, before fusion: runs the networks on
  the keyframe (the previous map's centres and 3D features are the adapter's memory) and keeps the
  local features for the :meth:`fuse_pairs` (rows ``gi`` <- GRU(local ``li``, global)) and
  :meth:`append` calls that follow (appended Gaussians take the local value, in the order the
  mapper appends them: local rows not in ``li``, in ``fusion.unpaired_in_morton_order``).

Queries decode the stored features with D_sem into the text space (Sec. 4.2 "Open-Vocabulary 3D
Reasoning"); ``classify`` is the softmax of ``temperature * cos`` (P^3D of the 2D-3D ensemble).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .. import semantics
from ..errors import EmbeddingSpaceError, StateError
from ..fusion import unpaired_in_morton_order
from ..gaussians import GaussianStore
from .model import Geometry3DModel, gaussian_inputs, load_checkpoint

_CHUNK = 65536
"""Rows decoded at once in queries (bounds the [rows, D] temporary)."""

_MODELS: dict[tuple[str | None, str], tuple[Geometry3DModel, dict]] = {}
"""Loaded checkpoints per (path, device): maps share the (read-only) networks."""


def shared_model(path: str | None, device: torch.device) -> tuple[Geometry3DModel, dict]:
    key = (path, str(device))
    if key not in _MODELS:
        _MODELS[key] = load_checkpoint(path, device)
    return _MODELS[key]


class Feature3DField:
    """Stored 3D features ``g3d`` [M, D^s] float16 and the networks that make, fuse and decode them.

    Args:
        config: the map's settings (``full_checkpoint``: None = the shipped weights).
        codebook: the map's codebook (its features are the 2D features s of local Gaussians).
        model: optional networks (training and tests); default: the config's checkpoint.
    """

    state_key = "field_3d"

    def __init__(self, config, codebook: semantics.Codebook, device, backend: str = "auto",
                 model: tuple[Geometry3DModel, dict] | None = None):
        self.config, self.codebook = config, codebook
        self.device = torch.device(device)
        self.model, self.info = model if model is not None else shared_model(config.full_checkpoint, self.device)
        self.spec = self.model.spec
        self.store = GaussianStore({"g3d": ((self.spec.out_dim,), torch.float16)}, self.device)
        self._local: torch.Tensor | None = None  # [N, D^s] float32 of the keyframe being fused
        self._li: torch.Tensor | None = None
        self._new: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.store)

    @property
    def features(self) -> torch.Tensor:  # [M, D^s] float16
        return self.store["g3d"]

    # ------------------------------------------------------------------ ingest
    def check_frame(self, frame) -> None:
        if not frame.has_perception:
            return
        D, space = int(frame.instance_features.shape[1]), frame.embedding_space
        if D != self.spec.text_dim:
            raise EmbeddingSpaceError(
                f"instance_features: dimension {D}, the full variant's checkpoint expects {self.spec.text_dim}")
        if space is not None and space not in self.info["spaces"]:
            raise EmbeddingSpaceError(
                f"embedding_space: {space!r} is not one the full variant's checkpoint was trained on "
                f"({', '.join(self.info['spaces'])})")

    @torch.no_grad()
    def prepare(self, local, entry: torch.Tensor, li: torch.Tensor, gi: torch.Tensor, map_means: torch.Tensor,
                pose: torch.Tensor) -> None:
        raw = gaussian_inputs(local.colors, local.quats, local.confidence, local.depth, pose)
        memory = (map_means, self.features) if len(self.store) else None
        book = self.codebook.features.float() if len(self.codebook) else torch.zeros((0, self.spec.text_dim), device=self.device)
        self._local = self.model.local_features(local.means, raw, entry, book, memory)
        # the rows the mapper appends, in its order (Morton order of their cells, not ascending)
        self._li, self._new = li, unpaired_in_morton_order(local, li)

    def fuse_pairs(self, gi: torch.Tensor, entry: torch.Tensor, wl: torch.Tensor, wg: torch.Tensor) -> None:
        if gi.numel() == 0:
            return
        if self._local is None or self._li.numel() != gi.numel():
            raise RuntimeError("Feature3DField.fuse_pairs without a matching prepare() of the keyframe")
        with torch.no_grad():
            self.store.will_write(gi)
            g = self.store["g3d"]
            g[gi] = self.model.fuse(self._local.index_select(0, self._li), g.index_select(0, gi)).to(g.dtype)

    def append(self, entry: torch.Tensor, confidence: torch.Tensor) -> None:
        n = int(entry.shape[0])
        if n == 0:
            return
        if self._local is None or self._new.numel() != n:
            raise RuntimeError("Feature3DField.append without a matching prepare() of the keyframe")
        self.store.append(g3d=self._local.index_select(0, self._new).to(torch.float16))
        self._local = self._li = self._new = None

    # ------------------------------------------------------------------ queries
    @torch.no_grad()
    def decoded(self, rows: slice | None = None) -> torch.Tensor:
        """D_sem(g_hat) of the stored rows, unit norm: [M, text_dim] float32."""
        g = self.features if rows is None else self.features[rows]
        return F.normalize(self.model.decode(g), dim=1)

    @torch.no_grad()
    def query(self, text: torch.Tensor) -> torch.Tensor:
        """cos(t, D_sem(g_hat)) per stored row and query: [M, Q] (or [M] for one query) float32.

        Equal to ``decoded() @ t.T`` but without the [M, text_dim] decoding: the decoder is
        ``y = W2 a + b2`` on its hidden layer ``a`` [M, H] and D_sem = mu + rho * y / |y|, so
        ``t . D_sem = t . mu + rho (a . W2^T t + t . b2) / |y|`` and
        ``|D_sem|^2 = |mu|^2 + rho^2 + 2 rho (a . W2^T mu + mu . b2) / |y|``, with
        ``|y|^2 = a^T (W2^T W2) a + 2 a . W2^T b2 + |b2|^2``: every product is [M, H] by [H, .].
        """
        t, single = semantics._as_queries(text, self.spec.text_dim, self.device)
        model = self.model
        lin1, lin2 = model.decoder[0], model.decoder[2]
        W2, b2, mu = lin2.weight.float(), lin2.bias.float(), model.target_mean.float()
        rho = (1.0 - (mu * mu).sum()).clamp_min(0.0).sqrt()
        gram, w2b = W2.T @ W2, W2.T @ b2  # [H, H], [H]
        rhs = torch.cat([W2.T @ t.T, (W2.T @ mu)[:, None]], 1)  # [H, Q + 1]
        tb = torch.cat([t @ b2, (mu @ b2)[None]])  # [Q + 1]
        tmu = t @ mu  # [Q]
        M = len(self.store)
        out = torch.empty((M, t.shape[0]), device=self.device)
        for a in range(0, M, _CHUNK):
            h = torch.relu(lin1(self.features[a:a + _CHUNK].float()))  # [m, H]
            ny = ((h @ gram) * h).sum(1) + 2 * (h @ w2b) + (b2 * b2).sum()
            inv_ny = ny.clamp_min(1e-24).rsqrt()[:, None]  # 1 / |y|
            dots = (h @ rhs + tb) * inv_ny  # [m, Q + 1]: t . y / |y| and mu . y / |y|
            norm_d = ((mu * mu).sum() + rho * rho + 2 * rho * dots[:, -1:]).clamp_min(1e-24).sqrt()
            out[a:a + _CHUNK] = (tmu + rho * dots[:, :-1]) / norm_d
        return out[:, 0] if single else out

    @torch.no_grad()
    def classify(self, classes: torch.Tensor, temperature: float, return_probs: bool = False):
        cos = self.query(classes)
        if cos.ndim == 1:
            cos = cos[:, None]
        probs = torch.softmax(temperature * cos, dim=1)
        if return_probs:
            return probs
        conf, labels = probs.max(1)
        return labels, conf

    # ------------------------------------------------------------------ memory & state
    def nbytes(self) -> int:
        return self.store.nbytes()

    def held_nbytes(self) -> int:
        return self.store.held_nbytes()

    def view(self) -> dict:
        return {"features_3d": self.features}

    def state_dict(self, copy: bool = True) -> dict:
        return {"g3d": self.store.state_dict(copy)["g3d"], "checkpoint_sha256": self.info["sha256"],
                "out_dim": self.spec.out_dim}

    def load_state_dict(self, state: dict | None, num_gaussians: int) -> None:
        if state is None:
            raise StateError("state has no 3D feature field (saved by a fast-variant map?)")
        if state.get("checkpoint_sha256") != self.info["sha256"]:
            raise StateError("the state's 3D features were made by another checkpoint "
                             f"(sha256 {str(state.get('checkpoint_sha256'))[:12]}.., this map's {self.info['sha256'][:12]}..)")
        self.store.load_state_dict({"g3d": state["g3d"]})
        if len(self.store) != num_gaussians:
            raise ValueError(f"3D features have {len(self.store)} rows, the geometry {num_gaussians}")
