"""Semantic fields of the map: per-Gaussian semantics that the mapper appends to, fuses and queries.

Every field follows one protocol (:class:`SemanticField`), so :class:`~embodiedsplat.OnlineMapper`
only orchestrates and a new field (e.g. the full variant's 3D features) is a new class here plus an
entry in :data:`FIELDS_BY_MODE`, without touching the mapper:

* :class:`SparseField`: the sparse coefficient field of the paper (Sec. 4.1): per Gaussian L-1
  (codebook id, weight) slots, fused by Algorithm 1; queries by eq. 7-8 over the CLIP global codebook.
  Every mode has it first: it is the map's index of codebook entries (``GaussianView.sem_idx/sem_w``,
  the search of the service).
* :class:`DenseField`: the eq. 3 baseline: one confidence-weighted D-dim feature per Gaussian.

The fields share the mapper's :class:`~embodiedsplat.semantics.Codebook` (the instance features of
all keyframes, in id order): a local Gaussian's evidence is the codebook id of its instance
(``entry``, -1 = none) and its confidence. Fusion takes the confidences of both sides *before*
the frame's geometry fusion (eq. 2b changes them), which is what Algorithm 1 uses.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from . import _fields_numba, _quantized_numba, quantized, semantics
from .backends import resolve_backend
from .config import MapConfig
from .errors import SparseFieldError
from .fusion import weighted_mean
from .gaussians import GaussianStore


def write_out(res: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """Copy scores ``res`` into a caller's buffer ``out`` (float32, the same shape) and return ``out``;
    SparseFieldError naming ``out`` otherwise."""
    if not isinstance(out, torch.Tensor) or out.shape != res.shape or out.dtype != torch.float32:
        got = (tuple(out.shape), out.dtype) if isinstance(out, torch.Tensor) else type(out).__name__
        raise SparseFieldError("out", f"got {got}, expected {tuple(res.shape)} float32")
    return out.copy_(res)


@runtime_checkable
class SemanticField(Protocol):
    """What the mapper needs of a semantic field (one row per map Gaussian, in map order)."""

    def __len__(self) -> int: ...

    def append(self, entry: torch.Tensor, confidence: torch.Tensor) -> None:
        """New Gaussians: ``entry`` [n] int64 codebook ids (-1 = no instance), ``confidence`` [n] float32."""

    def fuse_pairs(self, gi: torch.Tensor, entry: torch.Tensor, wl: torch.Tensor, wg: torch.Tensor) -> None:
        """Fuse local evidence into map rows ``gi`` [P] int64 (each at most once): ``entry`` [P] int64
        (-1 = none: row unchanged), ``wl`` / ``wg`` [P] float32 local / global confidences before fusion."""

    def query(self, text: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """Cosine similarity [M, Q] (or [M] for a [D] query) with text embeddings [Q, D] (or [D]);
        written into ``out`` (float32, that shape) when given."""

    def classify(self, classes: torch.Tensor, temperature: float, return_probs: bool = False):
        """probs [M, C], or (labels [M] int64, -1 = no semantics; confidence [M]) over C class prompts."""

    def nbytes(self) -> int:
        """Bytes the field stores (tensors of live rows)."""

    def view(self) -> dict:
        """The field's tensors as :class:`~embodiedsplat.mapper.GaussianView` keyword arguments."""

    def state_dict(self, copy: bool = True) -> dict | None:
        """Its tensors: copies, or (``copy=False``, optional: a field without it always copies) views of
        the live rows (see ``OnlineMapper.state_dict``)."""

    def load_state_dict(self, state: dict | None, num_gaussians: int) -> None: ...


class SparseField:
    """Codebook ids + weights per Gaussian (Algorithm 1), queried through the codebook (eq. 4, 7-8).

    Caches: ``sem_idx`` [M, L-1] int32, ``sem_w`` [M, L-1] float32/float16, sorted by weight
    descending; a slot is live iff its weight is > 0. With ``semantic_weight_dtype="uint8"`` the
    quantised layout of :mod:`embodiedsplat.quantized`: int16 ids (int32 past 32,767 entries), uint8
    weights (max-scaled: the largest in [128, 255]; queries divide by the row sum), and a float16
    scale ``sem_scale`` [M] that fusion needs.

    Args:
        config: the map's settings (``cache_length``, ``semantic_weight_dtype``, ``classify_rule``).
        codebook: the map's codebook (shared, not owned).
        backend: of :meth:`fuse_pairs`: "auto" (numba for CPU float32 weights), "numba" or "torch".
    """

    state_key = "store"
    """The caches are saved beside the geometry in ``state["store"]`` (the STATE_VERSION 1 layout)."""

    def __init__(self, config: MapConfig, codebook: semantics.Codebook, device, backend: str = "auto"):
        self.config, self.codebook, self.backend = config, codebook, backend
        self.device = torch.device(device)
        S = config.cache_length - 1
        self.quantized = config.semantic_weight_dtype == "uint8"
        if self.quantized:
            spec = {"sem_idx": ((S,), quantized.id_dtype(len(codebook))), "sem_w": ((S,), torch.uint8),
                    "sem_scale": ((), torch.float16)}
        else:
            spec = {"sem_idx": ((S,), torch.int32), "sem_w": ((S,), semantics._DTYPES[config.semantic_weight_dtype])}
        self.caches = GaussianStore(spec, self.device)

    def _widen_ids(self) -> None:
        """Quantised caches: int16 ids become int32 once the codebook outgrows them (before ids past
        32,766 are written)."""
        want = quantized.id_dtype(len(self.codebook))
        if self.quantized and self.caches.fields["sem_idx"][1] != want:
            shape = self.caches.fields["sem_idx"][0]
            self.caches.fields["sem_idx"] = (shape, want)
            self.caches.data["sem_idx"] = self.caches.data["sem_idx"].to(want)

    def __len__(self) -> int:
        return len(self.caches)

    @property
    def sem_idx(self) -> torch.Tensor:  # [M, L-1] int32
        return self.caches["sem_idx"]

    @property
    def sem_w(self) -> torch.Tensor:  # [M, L-1] float (uint8 when quantised)
        return self.caches["sem_w"]

    @property
    def sem_scale(self) -> torch.Tensor | None:  # [M] float16 (quantised caches only)
        return self.caches["sem_scale"] if self.quantized else None

    def append(self, entry: torch.Tensor, confidence: torch.Tensor) -> None:
        n, S = int(entry.shape[0]), self.caches.fields["sem_idx"][0][0]
        if n == 0:
            return
        self._widen_ids()
        sem_idx = torch.zeros((n, S), dtype=self.sem_idx.dtype, device=self.device)
        sem_w = torch.zeros((n, S), dtype=self.sem_w.dtype, device=self.device)
        has = entry >= 0
        sem_idx[:, 0] = torch.where(has, entry, 0).to(sem_idx.dtype)
        if self.quantized:  # one live slot: all 255 of the row; U = omega * omega (raw weight x confidence)
            sem_w[:, 0] = torch.where(has, quantized.QUANT, 0).to(torch.uint8)
            scale = torch.where(has, confidence.float() * confidence.float(), 0.0).to(torch.float16)
            self.caches.append(sem_idx=sem_idx, sem_w=sem_w, sem_scale=scale)
            return
        sem_w[:, 0] = torch.where(has, confidence, 0.0).to(sem_w.dtype)  # Omega_l(i, 0) = omega(i)
        self.caches.append(sem_idx=sem_idx, sem_w=sem_w)

    def fuse_pairs(self, gi: torch.Tensor, entry: torch.Tensor, wl: torch.Tensor, wg: torch.Tensor) -> None:
        if gi.numel() == 0:
            return
        self.announce(gi)
        self.fuse_rows(gi, entry, wl, wg)

    def announce(self, gi: torch.Tensor) -> None:
        """The first half of :meth:`fuse_pairs`: rows ``gi`` [P] int64 are about to be fused (ids widened
        where the codebook needs it, ``will_write`` of the caches)."""
        if self.quantized:
            self._widen_ids()
        self.caches.will_write(gi)   # the rows are updated in place by fuse_rows

    def fuse_rows(self, gi: torch.Tensor, entry: torch.Tensor, wl: torch.Tensor, wg: torch.Tensor) -> None:
        """The second half of :meth:`fuse_pairs`, for rows :meth:`announce` announced: it writes only rows
        ``gi``, so calls on disjoint parts of the announced rows may run on two threads at once."""
        if gi.numel() == 0:
            return
        if self.quantized:
            fits = wl.dtype == wg.dtype == torch.float32
            if resolve_backend(self.backend, self.device, fits) == "numba":
                _quantized_numba.update_quantized_numba(self.sem_idx, self.sem_w, self.sem_scale, gi.contiguous(),
                                                        entry.contiguous(), wl.contiguous(), wg.contiguous())
            else:
                quantized.fuse_torch(self.sem_idx, self.sem_w, self.sem_scale, gi, entry, wl.float(), wg.float(),
                                     semantics.update_sparse_caches)
            return
        idx, w = self.sem_idx, self.sem_w
        fits = w.dtype == torch.float32 and wl.dtype == wg.dtype == torch.float32
        if resolve_backend(self.backend, self.device, fits) == "numba":
            _fields_numba.update_caches_numba(idx, w, gi.contiguous(), entry.contiguous(), wl.contiguous(), wg.contiguous())
            return
        # torch reference: Algorithm 1 on [P, L] caches whose L-th slot is the scratch slot
        P, S = gi.numel(), idx.shape[1]
        g_idx = torch.cat([idx[gi], torch.zeros((P, 1), dtype=idx.dtype, device=self.device)], 1)
        g_w = torch.cat([w[gi].float(), torch.zeros((P, 1), dtype=torch.float32, device=self.device)], 1)
        new_idx, new_w = semantics.update_sparse_caches(g_idx, g_w, wg, entry, wl, wl)
        idx[gi] = new_idx[:, :S]
        w[gi] = new_w[:, :S].to(w.dtype)

    def query(self, text: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        return semantics.codebook_similarity(self.sem_idx, self.sem_w, self.codebook.stored, text, out=out)

    def classify(self, classes: torch.Tensor, temperature: float, return_probs: bool = False):
        return semantics.classify(
            self.sem_idx, self.sem_w, self.codebook.stored, classes, temperature, return_probs, self.config.classify_rule
        )

    def nbytes(self) -> int:
        """Bytes of the caches (the codebook is the mapper's; ``memory.memory_report`` counts both)."""
        return self.caches.nbytes()

    def held_nbytes(self) -> int:
        """Bytes the caches' buffers hold (capacity, see ``GaussianStore.held_nbytes``)."""
        return self.caches.held_nbytes()

    def view(self) -> dict:
        return {"sem_idx": self.sem_idx, "sem_w": self.sem_w, "codebook": self.codebook.stored}

    def state_dict(self, copy: bool = True) -> dict:
        return self.caches.state_dict(copy)

    def load_state_dict(self, state: dict, num_gaussians: int) -> None:
        names = ("sem_idx", "sem_w", "sem_scale") if self.quantized else ("sem_idx", "sem_w")
        if self.quantized:  # the saved id width (int16, or int32 after the codebook outgrew it)
            ids = state["sem_idx"]
            if ids.dtype not in (torch.int16, torch.int32):
                raise ValueError(f"sem_idx: got {ids.dtype}, expected int16 or int32 ids in a quantised state")
            self.caches.fields["sem_idx"] = (self.caches.fields["sem_idx"][0], ids.dtype)
        self.caches.load_state_dict({k: state[k] for k in names})
        if len(self.caches) != num_gaussians:
            raise ValueError(f"semantic caches have {len(self.caches)} rows, the geometry {num_gaussians}")


class DenseField:
    """The eq. 3 baseline: a D-dim float32 feature per Gaussian, the confidence-weighted mean (eq. 2a)
    of the codebook features of its instances. Gaussians without an instance hold 0 (score 0).

    The feature tensor exists once the codebook knows D (the first frame with perception); rows
    appended before that start at 0.
    """

    state_key = "dense"

    def __init__(self, config: MapConfig, codebook: semantics.Codebook, device, backend: str = "auto"):
        self.config, self.codebook = config, codebook
        self.device = torch.device(device)
        self.store: GaussianStore | None = None
        self._rows = 0  # rows appended while D was unknown

    def __len__(self) -> int:
        return self._rows if self.store is None else len(self.store)

    @property
    def features(self) -> torch.Tensor | None:  # [M, D] float32
        return None if self.store is None else self.store["features"]

    def _ensure(self) -> None:
        if self.store is None and self.codebook.dim is not None:
            D = self.codebook.dim
            self.store = GaussianStore({"features": ((D,), torch.float32)}, self.device)
            self.store.append(features=torch.zeros((self._rows, D), device=self.device))

    def _entry_features(self, entry: torch.Tensor) -> torch.Tensor:
        """[n] int64 codebook ids (-1 = none) -> [n, D] float32 features (0 for -1)."""
        if len(self.codebook) == 0:
            return torch.zeros((entry.shape[0], self.codebook.dim), device=self.device)
        return self.codebook.gather(entry.clamp_min(0)) * (entry >= 0)[:, None]

    def append(self, entry: torch.Tensor, confidence: torch.Tensor) -> None:
        self._ensure()
        if self.store is None:
            self._rows += int(entry.shape[0])
        elif entry.shape[0]:
            self.store.append(features=self._entry_features(entry))

    def fuse_pairs(self, gi: torch.Tensor, entry: torch.Tensor, wl: torch.Tensor, wg: torch.Tensor) -> None:
        self._ensure()
        if self.store is None:
            return
        has = entry >= 0
        g = gi[has]
        self.store.will_write(g)
        feats = self.store["features"]
        feats[g] = weighted_mean(self._entry_features(entry[has]), feats[g], wl[has], wg[has])

    def _scores(self, text: torch.Tensor) -> torch.Tensor:
        t, single = semantics._as_queries(text, self.codebook.dim, self.device)
        f = self.store["features"]
        out = (f @ t.T) / f.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return out[:, 0] if single else out

    def query(self, text: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        res = self._scores(text)
        return res if out is None else write_out(res, out)

    def classify(self, classes: torch.Tensor, temperature: float, return_probs: bool = False):
        cos = self._scores(classes)
        if cos.ndim == 1:
            cos = cos[:, None]
        probs = torch.softmax(temperature * cos, dim=1)
        dead = self.store["features"].abs().sum(1) == 0
        probs = torch.where(dead[:, None], torch.zeros_like(probs), probs)
        if return_probs:
            return probs
        conf, labels = probs.max(1)
        return torch.where(dead, -1, labels), conf

    def nbytes(self) -> int:
        return 0 if self.store is None else self.store.nbytes()

    def held_nbytes(self) -> int:
        return 0 if self.store is None else self.store.held_nbytes()

    def view(self) -> dict:
        return {"features": self.features}

    def state_dict(self, copy: bool = True) -> dict | None:
        return None if self.store is None else self.store.state_dict(copy)

    def load_state_dict(self, state: dict | None, num_gaussians: int) -> None:
        if state is None:
            self.store, self._rows = None, num_gaussians
            return
        D = state["features"].shape[1]
        self.store = GaussianStore({"features": ((D,), torch.float32)}, self.device)
        self.store.load_state_dict(state)
        if len(self.store) != num_gaussians:
            raise ValueError(f"dense features have {len(self.store)} rows, the geometry {num_gaussians}")


FIELDS_BY_MODE: dict[str, tuple[type, ...]] = {"sparse": (SparseField,), "dense": (SparseField, DenseField)}
"""The fields of each ``MapConfig.semantic_mode``, in order: the sparse field first, the last one
answers :meth:`~embodiedsplat.OnlineMapper.query` and ``classify`` (``features="2d"``). A full-variant
map (``MapConfig.variant``) appends the 3D feature field (:class:`~embodiedsplat.full.field.Feature3DField`)."""


def make_fields(config: MapConfig, codebook: semantics.Codebook, device, backend: str = "auto") -> list:
    """The semantic fields of a map with ``config`` (see :data:`FIELDS_BY_MODE`)."""
    fields = [cls(config, codebook, device, backend) for cls in FIELDS_BY_MODE[config.semantic_mode]]
    if config.variant == "full":  # the 3D feature field comes last; the 2D field answers features="2d"
        from .full.field import Feature3DField

        fields.append(Feature3DField(config, codebook, device, backend))
    return fields
