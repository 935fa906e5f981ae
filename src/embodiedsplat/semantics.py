"""CLIP global codebook, sparse coefficient field (Sec. 4.1, Algorithm 1) and queries (eq. 4, 7-8).

Conventions: a Gaussian's caches are ``idx [L-1] int32`` / ``w [L-1] float``; a slot is live iff its
weight is > 0 (Algorithm 1 zeroes both index and weight of pruned slots, so index 0 with weight 0
is an empty slot). The L-th slot of Algorithm 1 is scratch: :func:`update_sparse_caches` takes and
returns ``[P, L]`` caches whose last slot is zero on return, and the map stores only ``L-1`` slots.
"""

from __future__ import annotations

import torch

from . import kernels, packed_codebook
from .errors import EmbeddingSpaceError
from .packed_codebook import PackedCodebook

_DTYPES = {"float32": torch.float32, "float16": torch.float16}


def update_sparse_caches(
    g_idx: torch.Tensor,
    g_w: torch.Tensor,
    g_conf: torch.Tensor,
    l_idx: torch.Tensor,
    l_w: torch.Tensor,
    l_conf: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Algorithm 1 ("Online Fusion of Index/Weight Caches"), vectorised over P Gaussian pairs.

    Args:
        g_idx: [P, L] int global index caches I_g^{t-1}(m_i).
        g_w: [P, L] float global weight caches Omega_g^{t-1}(m_i).
        g_conf: [P] float global confidences omega_g^{t-1}(m_i).
        l_idx: [P] int first entry of the local index cache I_l^t(i, 0); rows with ``l_idx < 0``
            (the local Gaussian has no instance) are returned unchanged: there is no new evidence.
        l_w: [P] float first entry of the local weight cache Omega_l^t(i, 0).
        l_conf: [P] float local confidences omega_l^t(i).

    Returns:
        (idx [P, L], w [P, L]): the new global caches, sorted by weight descending (stable), with
        the tail slot zeroed (index 0, weight 0).
    """
    if g_idx.ndim != 2 or g_w.shape != g_idx.shape:
        raise ValueError(f"g_idx and g_w must be [P, L] of one shape, got {tuple(g_idx.shape)} and {tuple(g_w.shape)}")
    P = g_idx.shape[0]
    for name, t in (("g_conf", g_conf), ("l_idx", l_idx), ("l_w", l_w), ("l_conf", l_conf)):
        if tuple(t.shape) != (P,):
            raise ValueError(f"{name} must be [P] = [{P}], got {tuple(t.shape)}")
    wdtype = torch.promote_types(g_w.dtype, torch.float32)
    gw = g_w.to(wdtype)
    gc, lc, lw = g_conf.to(wdtype), l_conf.to(wdtype), l_w.to(wdtype)
    has_local = l_idx >= 0
    denom = gc + lc
    safe = denom > 0
    keep = torch.where(safe, gc / torch.where(safe, denom, torch.ones_like(denom)), torch.ones_like(denom))
    inject = torch.where(safe, lc / torch.where(safe, denom, torch.ones_like(denom)), torch.zeros_like(denom))

    w = gw * keep[:, None]  # line 3
    new_w = inject * lw  # line 4
    new_i = l_idx.to(g_idx.dtype)  # line 1-2
    head = w[:, :-1]
    if bool((head[:, :-1] >= head[:, 1:]).all()):
        # Lines 5-6 when the carried-over cache is already sorted (always true inside the map):
        # a stable descending sort of [head, new] inserts ``new`` after every weight >= it.
        pos = (head >= new_w[:, None]).sum(1, keepdim=True)  # [P, 1]
        slot = torch.arange(w.shape[1], device=w.device)[None]  # [1, L]
        src = (slot - (slot > pos).long()).clamp_max(w.shape[1] - 2)
        w = torch.where(slot == pos, new_w[:, None], torch.gather(head, 1, src))
        idx = torch.where(slot == pos, new_i[:, None], torch.gather(g_idx[:, :-1], 1, src))
    else:
        idx = g_idx.clone()
        idx[:, -1] = new_i
        w = w.clone()
        w[:, -1] = new_w
        order = torch.argsort(w, dim=1, descending=True, stable=True)  # line 5
        w = torch.gather(w, 1, order)
        idx = torch.gather(idx, 1, order)
    w[:, -1] = 0  # line 6
    idx[:, -1] = 0
    w = torch.where(has_local[:, None], w, gw)
    idx = torch.where(has_local[:, None], idx, g_idx)
    return idx, w.to(g_w.dtype)


def normalized_weights(w: torch.Tensor) -> torch.Tensor:
    """[M, S] raw weights -> float32 weights summing to 1 over live slots (rows without any: 0)."""
    wf = w.float().clamp_min(0)
    total = wf.sum(1, keepdim=True)
    return torch.where(total > 0, wf / total.clamp_min(1e-30), torch.zeros_like(wf))


def as_float32(codebook) -> torch.Tensor:
    """[K, D] float32 rows of a codebook as ``GaussianView.codebook`` holds it: a float tensor, or a
    :class:`PackedCodebook` (decoded: a new tensor)."""
    return codebook.float()


def recover_features(sem_idx: torch.Tensor, sem_w: torch.Tensor, codebook: torch.Tensor) -> torch.Tensor:
    """Eq. 4: per-Gaussian feature as the renormalised sparse combination of codebook rows.

    sem_idx [M, S] int, sem_w [M, S] float, codebook [K, D] -> [M, D] float32. Dense (O(M S D)):
    the reference path, and what the dense query recovers.
    """
    wn = normalized_weights(sem_w)
    out = torch.zeros(sem_idx.shape[0], codebook.shape[1], dtype=torch.float32, device=codebook.device)
    if codebook.shape[0] == 0:
        return out
    codebook = as_float32(codebook) if isinstance(codebook, PackedCodebook) else codebook
    for j in range(sem_idx.shape[1]):  # S <= L-1 slots, not a loop over Gaussians
        out += wn[:, j : j + 1] * codebook[sem_idx[:, j].long()].float()
    return out


def _as_queries(text: torch.Tensor, dim: int, device) -> tuple[torch.Tensor, bool]:
    t = torch.as_tensor(text)
    single = t.ndim == 1
    t = t[None] if single else t
    if t.ndim != 2 or t.shape[1] != dim:
        raise EmbeddingSpaceError(f"query embeddings: got shape {tuple(torch.as_tensor(text).shape)}, expected [Q, {dim}] or [{dim}]")
    if not torch.isfinite(t).all():
        raise EmbeddingSpaceError("query embeddings contain NaN or inf")
    t = t.to(device, torch.float32)
    return t / t.norm(dim=1, keepdim=True).clamp_min(1e-12), single


def entry_similarity(codebook: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    """Eq. 7: cos(t, C_k) of every codebook entry ``codebook`` [K, D] (unit rows) with the normalised
    ``text`` [Q, D] -> [K, Q] float32 (the table eq. 8 sums; ``text`` [D] is one column).

    On CPU, for a float32 / float16 codebook and Q <= 64: :func:`kernels.entry_cosines` (for Q >= 2
    each column alone in a SIMD lane: the same values whatever batch of >= 2 a text comes in), but
    one text on a float16 codebook :func:`kernels.half_matmul_t` (~5x faster there); else torch.
    A :class:`~embodiedsplat.packed_codebook.PackedCodebook` (``codebook_dtype="int11"`` etc.):
    :func:`packed_codebook.cosines` (codes read in place, any Q, any device)."""
    t, _ = _as_queries(text, codebook.shape[1], codebook.device)
    if isinstance(codebook, PackedCodebook):
        return packed_codebook.cosines(codebook, t)
    cpu = codebook.device.type == "cpu"
    small = codebook.shape[0] > 0 and 1 <= t.shape[0] <= kernels.COSINE_MAX_QUERIES
    lone_half = codebook.dtype == torch.float16 and t.shape[0] == 1
    if cpu and small and codebook.dtype in (torch.float16, torch.float32) and not lone_half:
        return kernels.entry_cosines(codebook, t)  # threaded rows; float16 decoded in registers
    if codebook.dtype == torch.float16 and cpu:
        return kernels.half_matmul_t(codebook, t)  # no [K, D] float32 copy per call
    return codebook.float() @ t.T


def codebook_similarity(
    sem_idx: torch.Tensor, sem_w: torch.Tensor, codebook: torch.Tensor, text: torch.Tensor,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. 7-8: cos(t, C_k) for all K entries (O(KD)), then a sparse weighted sum (O(M(L-1))).

    text [Q, D] or [D] -> [M, Q] (or [M]) float32. Never materialises [M, L, Q] nor [M, D].
    ``out``: an optional float32 buffer of the result's shape ([M, Q], or [M] for a [D] text) on the
    map's device, written and returned (a caller that queries often skips a fresh [M, Q] allocation).
    """
    single = torch.as_tensor(text).ndim == 1
    entry = entry_similarity(codebook, text)  # [K, Q]
    if out is not None:
        if not isinstance(out, torch.Tensor) or out.ndim != (1 if single else 2):
            got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise kernels.SparseFieldError("out", f"got {got}, expected [M] for a [D] text or [M, Q] for [Q, D]")
        kernels.sparse_weighted_sum(sem_idx, sem_w, entry, out=out[:, None] if single else out)
        return out
    res = kernels.sparse_weighted_sum(sem_idx, sem_w, entry)
    return res[:, 0] if single else res


def dense_similarity(sem_idx: torch.Tensor, sem_w: torch.Tensor, codebook: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    """Reference path: recover features (eq. 4), normalise, then cosine. Same shapes as above."""
    t, single = _as_queries(text, codebook.shape[1], codebook.device)
    feats = recover_features(sem_idx, sem_w, codebook)
    feats = feats / feats.norm(dim=1, keepdim=True).clamp_min(1e-12)
    out = feats @ t.T
    return out[:, 0] if single else out


def entry_class_probabilities(codebook: torch.Tensor, classes: torch.Tensor, temperature: float) -> torch.Tensor:
    """softmax(temperature * cos(C_k, t_c)) over classes, per codebook entry: [K, C] float32."""
    if isinstance(codebook, PackedCodebook):
        return torch.softmax(temperature * entry_similarity(codebook, classes), dim=1)
    if codebook.device.type == "cpu" and codebook.dtype in (torch.float16, torch.float32):
        t, _ = _as_queries(classes, codebook.shape[1], codebook.device)
        return kernels.entry_softmax(codebook, t, float(temperature))  # fused, no float32 codebook copy
    return torch.softmax(temperature * entry_similarity(codebook, classes), dim=1)


def classify(
    sem_idx: torch.Tensor,
    sem_w: torch.Tensor,
    codebook: torch.Tensor,
    classes: torch.Tensor,
    temperature: float = 100.0,
    return_probs: bool = False,
    rule: str = "entry-softmax",
):
    """Per-Gaussian class probabilities P^2D over C class prompts [C, D].

    ``rule="entry-softmax"`` (the official implementation): ``softmax(temperature * cos)`` of each
    codebook entry against the prompts, then the sparse weighted sum of those per-entry
    distributions (a mixture of per-instance posteriors). ``rule="feature-softmax"``: the softmax of
    the eq. 8 scores, i.e. the posterior of the fused feature (what a dense per-Gaussian feature
    gives); its probabilities materialise [M, C], its labels on CPU come from a fused kernel
    (:func:`kernels.sparse_softmax_max`) that does not. On a [K, C] table past 256 KiB (20 prompts: K >
    3,276) that kernel reads the cosines as int16 codes: the labels are unchanged, the confidences within
    a factor exp(+-(temperature * e + 1.1e-4)) of the exact ones (e = :func:`kernels.quantization_bound`,
    ~1.3e-5 for 20 prompts at paper scale: 0.14% at T = 100).

    Returns ``probs [M, C]`` when ``return_probs``; else ``(labels [M] int64, confidence [M])``; the
    entry-softmax labels come from a fused argmax that never materialises [M, C]. Gaussians without
    semantics: label -1, probabilities 0.
    """
    if rule == "feature-softmax":
        entry = entry_similarity(codebook, classes)  # [K, C] float32 cosines
        if not return_probs and entry.device.type == "cpu":  # fused: no [M, C] scores nor probabilities
            return kernels.sparse_softmax_max(sem_idx, sem_w, entry, temperature)
        scores = kernels.sparse_weighted_sum(sem_idx, sem_w, entry)  # [M, C]
        live = (sem_w > 0).any(1)
        probs = torch.softmax(temperature * scores, dim=1) * live[:, None]
        if return_probs:
            return probs
        conf, labels = probs.max(1)
        return torch.where(live, labels, -1), conf
    if rule != "entry-softmax":
        raise ValueError(f"rule: got {rule!r}, expected 'entry-softmax' or 'feature-softmax'")
    table = entry_class_probabilities(codebook, classes, temperature)
    if return_probs:
        return kernels.sparse_weighted_sum(sem_idx, sem_w, table)
    return kernels.sparse_weighted_argmax(sem_idx, sem_w, table)


class Codebook:
    """The CLIP global codebook C: unit-norm instance features, ids increase monotonically.

    Records the embedding space and dimension of its first features; later features from another
    space or of another dimension raise :class:`EmbeddingSpaceError`. ``dtype``: "float32",
    "float16", or a packed width "int8" .. "int12" (:mod:`embodiedsplat.packed_codebook`: each entry
    rotated and rounded once, when it is appended; entries never change afterwards).
    """

    def __init__(self, device, dtype: str = "float32"):
        self.device = torch.device(device)
        self.dtype_name = dtype
        self.bits = packed_codebook.bits_of(dtype)
        self.dtype = torch.uint8 if self.bits else _DTYPES[dtype]
        self.space: str | None = None
        self.dim: int | None = None
        self._data = torch.zeros((0, 0), dtype=self.dtype, device=self.device)  # [cap, D] or [cap, B] codes
        self._scale = torch.zeros(0, dtype=torch.float32, device=self.device)    # [cap] (packed only)
        self.size = 0

    def __len__(self) -> int:
        return self.size

    @property
    def packed(self) -> bool:
        return self.bits is not None

    @property
    def features(self) -> torch.Tensor:
        """[K, D] the live entries (a packed codebook: decoded to float32, a new tensor)."""
        if self.packed:
            return self.stored.float() if self.dim is not None else torch.zeros((0, 0), device=self.device)
        return self._data[: self.size]

    @property
    def stored(self):
        """The live entries as queries read them: the [K, D] float tensor itself, or (packed) a
        :class:`PackedCodebook` of the live rows' codes and scales (views, no copy)."""
        if self.packed and self.dim is not None:
            return PackedCodebook(self._data[: self.size], self._scale[: self.size], self.dim, self.bits)
        return self.features

    def gather(self, ids: torch.Tensor) -> torch.Tensor:
        """[n] int64 ids (>= 0) -> [n, D] float32 entries (packed: only those rows decoded)."""
        if self.packed:
            return self.stored.rows(ids)
        return self._data[ids].float()

    def check(self, features: torch.Tensor, space: str | None, field: str = "instance_features") -> None:
        """Raise EmbeddingSpaceError unless ``features [M, D]`` may join this codebook."""
        if self.dim is not None and features.shape[1] != self.dim:
            raise EmbeddingSpaceError(
                f"{field}: dimension {features.shape[1]} does not match the map's codebook dimension {self.dim}"
            )
        if self.space is not None and space is not None and space != self.space:
            raise EmbeddingSpaceError(
                f"{field}: embedding space {space!r} does not match the map's space {self.space!r}"
            )

    def _width(self) -> int:
        return packed_codebook.row_bytes(self.dim, self.bits) if self.packed else self.dim

    def append(self, features: torch.Tensor, space: str | None = None) -> torch.Tensor:
        """Normalise and append [M_t, D] features; returns their ids [M_t] int64."""
        self.check(features, space)
        m = features.shape[0]
        if self.dim is None:
            self.dim = int(features.shape[1])
            self._data = torch.zeros((0, self._width()), dtype=self.dtype, device=self.device)
        if self.space is None and space is not None:
            self.space = space
        feats = features.to(self.device, torch.float32)
        feats = feats / feats.norm(dim=1, keepdim=True).clamp_min(1e-12)
        need = self.size + m
        if need > self._data.shape[0]:
            cap = max(need, int(self._data.shape[0] * 1.5) + 256)
            grown = torch.zeros((cap, self._width()), dtype=self.dtype, device=self.device)
            grown[: self.size] = self._data[: self.size]
            self._data = grown
            if self.packed:
                scale = torch.zeros(cap, dtype=torch.float32, device=self.device)
                scale[: self.size] = self._scale[: self.size]
                self._scale = scale
        if self.packed:
            codes, scale = packed_codebook.encode(feats, self.bits)
            self._data[self.size : need] = codes
            self._scale[self.size : need] = scale
        else:
            self._data[self.size : need] = feats.to(self.dtype)
        ids = torch.arange(self.size, need, device=self.device)
        self.size = need
        return ids

    def nbytes(self) -> int:
        """Bytes of the live entries (packed: codes and float32 scales)."""
        live = self._data[: self.size]
        return live.element_size() * live.numel() + (4 * self.size if self.packed else 0)

    def held_nbytes(self) -> int:
        """Bytes of the buffer (its capacity: growth slack included)."""
        return self._data.element_size() * self._data.numel() + self._scale.element_size() * self._scale.numel()

    def state_dict(self, copy: bool = True) -> dict:
        """``copy=False``: ``features`` is the live rows themselves (a view, on CPU): appends write only
        rows past ``size`` and growth moves to a new buffer, so those rows never change once written
        and the view stays exact while the map goes on (the caller copies it when it needs its own).
        A packed codebook saves ``codes`` [K, B] uint8 and ``scale`` [K] float32 (and ``bits``,
        ``format``) in place of ``features``: reloading gives the same bits."""
        if self.packed:
            codes, scale = self._data[: self.size].cpu(), self._scale[: self.size].cpu()
            return {"codes": codes.clone() if copy else codes, "scale": scale.clone() if copy else scale,
                    "bits": self.bits, "format": packed_codebook.FORMAT, "space": self.space, "dim": self.dim}
        feats = self.features.cpu()
        return {"features": feats.clone() if copy else feats, "space": self.space, "dim": self.dim}

    def load_state_dict(self, state: dict) -> None:
        """Load a state of any codebook dtype: float rows are encoded into a packed codebook, a packed
        state with another width or kind is decoded first."""
        self.space, self.dim = state["space"], state["dim"]
        if "codes" in state:
            if state.get("format") != packed_codebook.FORMAT:
                raise ValueError(f"codebook format: got {state.get('format')!r}, expected {packed_codebook.FORMAT!r}")
            codes, scale = state["codes"], state["scale"]
            if self.packed and int(state["bits"]) == self.bits:
                self._data = codes.to(self.device, torch.uint8).clone()
                self._scale = scale.to(self.device, torch.float32).clone()
                self.size = int(codes.shape[0])
                return
            feats = packed_codebook.decode(codes, scale.float(), int(state["dim"]), int(state["bits"]))
        else:
            feats = state["features"]
        self.size = int(feats.shape[0])
        if self.packed:
            self._data, self._scale = packed_codebook.encode(feats.to(self.device, torch.float32), self.bits) \
                if self.size else (torch.zeros((0, self._width() if self.dim else 0), dtype=torch.uint8,
                                               device=self.device), torch.zeros(0, device=self.device))
        else:
            self._data = feats.to(self.device, self.dtype).clone()
