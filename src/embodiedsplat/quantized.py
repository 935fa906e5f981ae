"""Quantised sparse coefficient field (``MapConfig(semantic_weight_dtype="uint8")``).

A Gaussian's L-1 slots are stored as

* ``sem_idx`` [M, S] int16 codebook ids while the codebook holds at most :data:`INT16_IDS` entries
  (int32 once it grows past that: :func:`id_dtype`);
* ``sem_w`` [M, S] uint8 weights of the live slots, **max-scaled**: the largest is in [128, 255],
  the others in proportion, sorted descending like Algorithm 1's caches (0 = dead slot). Queries
  divide by the row sum as for raw weights, so eq. 4 / eq. 8 read them unchanged; the weights that
  reach a score are ``q_j / sum_k q_k`` exactly;
* ``sem_scale`` [M] float16, U = (sum of the row's raw Algorithm 1 weights) x (the Gaussian's
  confidence omega_g). Algorithm 1 compares raw weights with the new entry's, so fusion needs the
  row's scale (raw weight j = q_j / sum q x U / omega_g); in the U form it stays O(1): Algorithm 1
  leaves ``w_j * omega_g`` of every carried slot unchanged and inserts the new entry at
  ``omega_l ** 2`` (line 3-4 with eq. 2b's omega_g' = omega_g + omega_l), while a fusion without
  instance evidence scales it by omega_g' / omega_g.

Rounding (:func:`quantize_weights`): for each of :data:`CANDIDATES` (32 row scales that put the
largest weight at 255 down to 128 in 31 equal steps) every slot rounds to nearest, and the row
keeps the candidate whose shares ``q_j / sum q`` are nearest the exact shares p_j in L1 (the first
on ties).
Rounding is monotone, so a row stays non-increasing; a slot that rounds to 0 dies (weight 0, id 0,
as Algorithm 1 prunes). Against a fixed total of 255 (largest remainder, the layout before), the
free denominator halves the share error on fused maps (``bench/memory.py``). :func:`quantize_weights`
is the torch reference (any device, the CUDA path); ``_quantized_numba`` computes the same bits on CPU.

Score error: with exact shares p_j and quantised shares q_j / sum q (both sum to 1) and per-entry
similarities e_j, the error of a row is sum_j (q_j / sum q - p_j) e_j, so
|error| <= (sum_j |q_j / sum q - p_j|) / 2 * (max_j e_j - min_j e_j) over its live slots; the kept
candidate's L1 term is at most the first candidate's (largest weight at 255), where every slot is
within half a step (0.5 / 255 of the largest weight) of its exact ratio. ``bench/memory.py`` measures it;
``tests/test_quantized.py`` checks the bound on random rows against float64.
"""

from __future__ import annotations

import torch

QUANT = 255
"""The largest quantised weight of a live row is in [QUANT / 2, QUANT]."""

CANDIDATES = torch.tensor([QUANT - k * (QUANT - 128) / 31 for k in range(32)], dtype=torch.float32)
"""[32] float32 target values of a row's largest weight that :func:`quantize_weights` tries, in order."""

INT16_IDS = 32767
"""Codebooks of up to this many entries keep int16 ids (ids 0..32766); larger ones use int32."""


def id_dtype(num_entries: int) -> torch.dtype:
    """The id dtype of a quantised field whose codebook holds ``num_entries`` entries."""
    return torch.int16 if int(num_entries) <= INT16_IDS else torch.int32


def _column_sum(x: torch.Tensor) -> torch.Tensor:
    """[P, S] -> [P, 1], summed left to right (the order of the numba kernel, so the bits agree)."""
    total = x[:, :1].clone()
    for j in range(1, x.shape[1]):
        total += x[:, j : j + 1]
    return total


def quantize_weights(w: torch.Tensor) -> torch.Tensor:
    """[P, S] float32 raw weights (>= 0, each row sorted descending; 0 = dead) -> [P, S] uint8.

    For each candidate c of :data:`CANDIDATES`: ``q_j = floor(p_j * (c / p_0) + 0.5)`` with exact
    shares ``p_j = w_j / sum w`` (p_0 the largest); the row keeps the first candidate with the
    smallest ``sum_j |q_j / sum q - p_j|`` (float32, sums left to right: the numba kernel's bits).
    Rows without a live slot are 0.
    """
    w = w.float()
    live = w > 0
    total = _column_sum(w)                                                           # [P, 1]
    ok = total > 0
    p = torch.where(live, w / torch.where(ok, total, 1.0), 0.0)                     # [P, S] exact shares
    p0 = torch.where(ok, p.amax(1, keepdim=True), 1.0)                                # the largest share
    best = torch.zeros_like(w)
    best_err = torch.full_like(total, float("inf"))
    for c in CANDIDATES.to(w.device):
        q = torch.where(live, torch.floor(p * (c / p0) + 0.5), 0.0)                 # <= c + 0.5 < 256
        qs = _column_sum(q)                                                          # >= 128 in a live row
        err = _column_sum((q / torch.where(qs > 0, qs, 1.0) - p).abs())
        better = err < best_err
        best = torch.where(better, q, best)
        best_err = torch.where(better, err, best_err)
    return torch.where(ok, best, 0.0).to(torch.uint8)


def row_total(q: torch.Tensor) -> torch.Tensor:
    """[P, S] uint8 -> [P] float32 sums of the quantised weights (the denominator of the shares)."""
    return _column_sum(q.float())[:, 0]


def dequantize(q: torch.Tensor, scale: torch.Tensor, confidence: torch.Tensor) -> torch.Tensor:
    """Raw Algorithm 1 weights [P, S] float32 of quantised rows: ``q / sum q * U / omega_g``.

    ``q`` [P, S] uint8, ``scale`` [P] float16/32 U, ``confidence`` [P] float32 omega_g (> 0)."""
    qs = row_total(q)
    step = torch.where(qs > 0, (scale.float() / confidence.float()) / torch.where(qs > 0, qs, 1.0), 0.0)
    return q.float() * step[:, None]


def fuse_torch(idx: torch.Tensor, q: torch.Tensor, scale: torch.Tensor, gi: torch.Tensor, entry: torch.Tensor,
               wl: torch.Tensor, wg: torch.Tensor, update) -> None:
    """Algorithm 1 on quantised rows ``gi`` [P] (torch reference, in place).

    ``idx`` [M, S] int16/int32, ``q`` [M, S] uint8, ``scale`` [M] float16 (the field's tensors),
    ``entry`` [P] int64 (-1 = no instance), ``wl`` / ``wg`` [P] float32 confidences before eq. 2b;
    ``update`` is :func:`embodiedsplat.semantics.update_sparse_caches`.
    """
    P, S = gi.numel(), idx.shape[1]
    u = scale[gi].float()
    den = wl + wg
    w = dequantize(q[gi], u, wg)                                                    # [P, S] raw weights
    zeros = torch.zeros((P, 1), device=idx.device)
    g_idx = torch.cat([idx[gi].to(torch.int64), zeros.long()], 1)
    new_idx, new_w = update(g_idx, torch.cat([w, zeros], 1), wg, entry, wl, wl)
    new_w = new_w[:, :S]
    has = entry >= 0
    u_new = torch.where(has, _column_sum(new_w)[:, 0] * den, u * (den / wg))
    q_new = torch.where(has[:, None], quantize_weights(new_w), q[gi])
    new_idx = torch.where(q_new > 0, new_idx[:, :S], 0)                            # rounded to 0: dead, id 0
    idx[gi] = torch.where(has[:, None], new_idx, g_idx[:, :S]).to(idx.dtype)
    q[gi] = q_new
    scale[gi] = u_new.to(scale.dtype)


def quantize_state(state: dict) -> dict:
    """A copy of an ``OnlineMapper.state_dict()`` with float32 / float16 caches as a quantised map's.

    What a finished map can be served from: ``OnlineMapper.from_state_dict(quantize_state(s))`` holds
    the same Gaussians with quantised caches (the error of one rounding, no drift of
    rounding at every fusion; see docs/performance.md). A state that is already quantised is returned
    as a shallow copy.
    """
    config = dict(state["config"])
    if config.get("semantic_weight_dtype") == "uint8":
        return dict(state)
    store = dict(state["store"])
    w = store["sem_w"].float()
    order = torch.argsort(w, dim=1, descending=True, stable=True)       # already sorted inside a map
    w, idx = torch.gather(w, 1, order), torch.gather(store["sem_idx"], 1, order)
    q = quantize_weights(w)
    book = state["codebook"]
    num_entries = int((book["codes"] if "codes" in book else book["features"]).shape[0])
    store["sem_idx"] = torch.where(q > 0, idx, 0).to(id_dtype(num_entries))
    store["sem_w"] = q
    store["sem_scale"] = (_column_sum(w)[:, 0] * store["confidence"].float()).to(torch.float16)
    config["semantic_weight_dtype"] = "uint8"
    return dict(state, config=config, store=store)
