"""Bit-packed codebook (``MapConfig(codebook_dtype="int11")``, or "int8" .. "int12").

Each entry (a unit row ``x`` [D]) is stored once, when it is appended (entries never change), as

* ``y = R x``: a fixed orthogonal rotation, random signs then a block Hadamard transform
  (:func:`rotate`; blocks of the largest power of two dividing D, at most 1024, so 256 for D = 768).
  Cosines are invariant under it; it spreads an outlier dimension (CLIP features have a few) over a
  block, so one large coordinate no longer sets the step of the whole row, and it makes the
  coordinates of any row close to Gaussian;
* ``scale`` float32: ``m = max_d |y_d|``;
* ``codes`` [B] uint8: for each coordinate the N-bit code c in [1, 2^N - 1] of the nearest of the
  :func:`levels` ``v_c`` to ``y_d / m``, packed little-endian (code d holds bits d N .. d N + N - 1 of
  the row's bytes), ``B = ceil(D N / 8)`` bytes (1,056 for D = 768, N = 11). The levels are those of
  an erf compander (Panter-Dite for Gaussian coordinates whose maximum is ~3.8 sigma: level density
  ~ p^(1/3)), denser near 0 where most coordinates are, with v = +-1 exact (the largest coordinate
  is exact); against uniform levels they cut the rms error ~1.2x (bench/memory.py, int11: 20-class
  labels agree 99.911% -> 99.927%, docs/performance.md, session 8).

Eq. 7 reads it without decoding the codebook to floats: ``cos(t, C_k) = m_k * v[c_k] . (R t)`` (the
text is rotated once per query, :func:`cosines`). Decoding (:func:`decode`) is for the readers that
want the features themselves (exports, the full variant, state conversion).

Error: coordinate d is within ``m * w(c) / 2`` of ``y_d``, w(c) the width of its level's cell (at
most :func:`max_cell` / 2 of the widest), so with a unit text the cosine error of entry k is
``|e_k . R t| <= m_k max_cell / 2 * ||R t||_1``. ``bench/memory.py`` measures what it does to scores
and 20-class labels (int8 moves too many labels: the reason the recommended width is 11 bits).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numba
import numpy as np
import torch

from .backends import resolve_backend

BITS = tuple(range(8, 13))
"""Code widths a packed codebook may have ("int8" .. "int12")."""
FORMAT = "sign-hadamard+erf-levels-v1"
"""Name of :func:`rotate` + :func:`levels` (kept in state dicts; another coding gets another name)."""
SIGMA = 0.26
"""Standard deviation of a rotated row's coordinates over its largest (~1 / 3.8) that :func:`levels` assume."""
_CHUNK = 256  # rows decoded / encoded at a time by the torch paths (bounded temporaries)


def bits_of(dtype: str) -> int | None:
    """The code width of a packed codebook dtype name ("int11" -> 11); None for other names."""
    if isinstance(dtype, str) and dtype.startswith("int") and dtype[3:].isdigit() and int(dtype[3:]) in BITS:
        return int(dtype[3:])
    return None


def row_bytes(dim: int, bits: int) -> int:
    """Bytes of one packed entry's codes (its float32 scale is 4 more)."""
    return (int(dim) * int(bits) + 7) // 8


def entry_bytes(dim: int, bits: int) -> int:
    """Bytes one entry holds: its codes and its float32 scale."""
    return row_bytes(dim, bits) + 4


@functools.cache
def _levels_np(bits: int) -> np.ndarray:
    half = 2 ** (bits - 1) - 1
    a = 1.0 / (math.sqrt(6.0) * SIGMA)
    v = torch.arange(-half, half + 1, dtype=torch.float64) / half
    lv = (torch.erfinv(v * math.erf(a)) / a).numpy()
    lv[0], lv[half], lv[-1] = -1.0, 0.0, 1.0
    return np.concatenate([[-1.0], lv]).astype(np.float32)                 # code 0 (unused) decodes as -1


def levels(bits: int) -> torch.Tensor:
    """[2^N] float32 value of each code (over the row's ``m``): code ``2^(N-1) + k`` is
    ``erfinv(k / (2^(N-1) - 1) * erf(a)) / a`` with ``a = 1 / (sqrt(6) SIGMA)``, odd in k, +-1 at the ends."""
    return torch.from_numpy(_levels_np(bits).copy())


def max_cell(bits: int) -> float:
    """The widest gap between two neighbouring levels (at the ends of [-1, 1])."""
    lv = _levels_np(bits)[1:].astype(np.float64)
    return float(np.diff(lv).max())


def _block(dim: int) -> int:
    return min(dim & -dim, 1024) if dim > 0 else 1


def rotation_signs(dim: int) -> np.ndarray:
    """[D] float32 +-1: the fixed signs of :func:`rotate` (a hash of the position; no RNG state)."""
    i = np.arange(dim, dtype=np.uint64)
    h = (i * np.uint64(0x9E3779B97F4A7C15) + np.uint64(0x632BE59BD9B4E019)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    h ^= h >> np.uint64(31)
    h = (h * np.uint64(0xBF58476D1CE4E5B9)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    h ^= h >> np.uint64(29)
    return np.where((h >> np.uint64(40)) & np.uint64(1), -1.0, 1.0).astype(np.float32)


def _hadamard(x: torch.Tensor) -> torch.Tensor:
    """Orthonormal Walsh-Hadamard transform of each block of :func:`_block` (D) coordinates of x [N, D]."""
    n, d = x.shape
    b = _block(d)
    y = x.reshape(n, d // b, b)
    h = 1
    while h < b:
        y = y.reshape(n, d // b, b // (2 * h), 2, h)
        y = torch.stack((y[:, :, :, 0] + y[:, :, :, 1], y[:, :, :, 0] - y[:, :, :, 1]), 3)
        h *= 2
    return y.reshape(n, d) / math.sqrt(b)


def rotate(x: torch.Tensor) -> torch.Tensor:
    """[N, D] float32 -> [N, D] float32 ``R x``: signs, then the block Hadamard transform (orthogonal)."""
    signs = torch.from_numpy(rotation_signs(x.shape[1])).to(x.device)
    return _hadamard(x.float() * signs)


def unrotate(y: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`rotate` (``R^T y``; the block Hadamard transform is its own inverse)."""
    signs = torch.from_numpy(rotation_signs(y.shape[1])).to(y.device)
    return _hadamard(y.float()) * signs


def _pack(codes: torch.Tensor, bits: int) -> torch.Tensor:
    """[n, D] int32 codes in [0, 2^bits) -> [n, B] uint8, little-endian bit stream per row."""
    n, d = codes.shape
    nb = row_bytes(d, bits)
    bit = (codes[:, :, None] >> torch.arange(bits, device=codes.device, dtype=torch.int32)) & 1  # [n, D, N]
    bit = bit.reshape(n, d * bits)
    bit = torch.nn.functional.pad(bit, (0, nb * 8 - d * bits)).reshape(n, nb, 8)
    return (bit << torch.arange(8, device=codes.device, dtype=torch.int32)).sum(2).to(torch.uint8)


def _unpack(packed: torch.Tensor, dim: int, bits: int) -> torch.Tensor:
    """[n, B] uint8 -> [n, D] int32 codes (the inverse of :func:`_pack`)."""
    n = packed.shape[0]
    bit = (packed.to(torch.int32)[:, :, None] >> torch.arange(8, device=packed.device, dtype=torch.int32)) & 1
    bit = bit.reshape(n, -1)[:, : dim * bits].reshape(n, dim, bits)
    return (bit << torch.arange(bits, device=packed.device, dtype=torch.int32)).sum(2)


_HINT_BINS = 8192  # uniform bins of [-1, 1] in the search hints of _codes_numba


@functools.cache
def _search_hint(bits: int) -> np.ndarray:
    """[_HINT_BINS] int64: for each uniform bin of [-1, 1], the index of the first cell boundary at or
    above its left edge (where :func:`_codes_numba` starts looking; it corrects any start)."""
    lv = _levels_np(bits)[1:]
    mid = (lv[1:] + lv[:-1]) / np.float32(2)
    edges = -1.0 + 2.0 * np.arange(_HINT_BINS) / _HINT_BINS
    return np.searchsorted(mid.astype(np.float64), edges, side="left").astype(np.int64)


@numba.njit(cache=True, nogil=True)
def _codes_numba(u, mid, hint, bits, out):  # pragma: no cover - compiled
    """``_pack(torch.bucketize(u, mid) + 1, bits)`` on the CPU: u [n, D] float32 in [-1, 1], mid [L]
    float32 ascending cell boundaries, hint (:func:`_search_hint`) -> out [n, B] uint8 (integers only
    after the comparisons, so the same bytes).

    Each coordinate's index is torch's: the first boundary ``b`` with ``b >= x`` (L for NaN). It starts
    at its bin's hint and steps down while the boundary below is >= x, then up while ``not b >= x``:
    it ends where the boundary below is < x and its own is >= x, the one such index of sorted
    boundaries, whatever the start (the hint only makes the steps few)."""
    n, d = u.shape
    nb = out.shape[1]
    size = mid.shape[0]
    bins = hint.shape[0]
    for r in range(n):
        acc = np.uint64(0)
        have = 0
        b = 0
        for j in range(d):
            x = u[r, j]
            if x != x:
                lo = size
            else:
                t = int((x + np.float32(1.0)) * np.float32(bins / 2))
                lo = hint[min(max(t, 0), bins - 1)]
                while lo > 0 and mid[lo - 1] >= x:
                    lo -= 1
                while lo < size and not (mid[lo] >= x):
                    lo += 1
            acc |= np.uint64(lo + 1) << np.uint64(have)               # code lo + 1 at stream bit j N
            have += bits
            while have >= 8:
                out[r, b] = np.uint8(acc & np.uint64(255))
                acc >>= np.uint64(8)
                have -= 8
                b += 1
        if have > 0:
            out[r, b] = np.uint8(acc & np.uint64(255))
            b += 1
        for k in range(b, nb):
            out[r, k] = 0


def encode(features: torch.Tensor, bits: int, backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """[n, D] float32 rows (unit, as the codebook stores them) -> (codes [n, B] uint8, scale [n] float32).

    The rotation and the row scales are torch's (any device); the codes of the rotated, scaled
    coordinates come from ``torch.bucketize`` and :func:`_pack`, or on the CPU (``backend`` "auto" /
    "numba") from :func:`_codes_numba`, the same bytes at ~1/10 of the cost."""
    if bits not in BITS:
        raise ValueError(f"bits: got {bits!r}, expected one of {BITS}")
    n, d = features.shape
    lv = levels(bits)[1:].to(features.device)                                      # [2^N - 1] codes 1 ..
    mid = (lv[1:] + lv[:-1]) / 2                                                   # cell boundaries
    codes = torch.empty((n, row_bytes(d, bits)), dtype=torch.uint8, device=features.device)
    scale = torch.empty(n, dtype=torch.float32, device=features.device)
    fast = resolve_backend(backend, features.device) == "numba"
    for a in range(0, n, _CHUNK):
        y = rotate(features[a:a + _CHUNK].float())
        m = y.abs().amax(1)                                                        # [c] float32
        u = (y / torch.where(m > 0, m, 1.0)[:, None]).contiguous()                 # in [-1, 1]
        if fast:
            _codes_numba(u.numpy(), mid.numpy(), _search_hint(bits), bits, codes[a:a + _CHUNK].numpy())
        else:
            codes[a:a + _CHUNK] = _pack(torch.bucketize(u, mid).to(torch.int32) + 1, bits)
        scale[a:a + _CHUNK] = m
    return codes, scale


def decode_rotated(codes: torch.Tensor, scale: torch.Tensor, dim: int, bits: int) -> torch.Tensor:
    """[n, B] uint8, [n] float32 -> [n, D] float32 ``m v[c]``: the rows in the rotated basis."""
    out = torch.empty((codes.shape[0], dim), dtype=torch.float32, device=codes.device)
    lv = levels(bits).to(codes.device)
    for a in range(0, codes.shape[0], _CHUNK):
        c = _unpack(codes[a:a + _CHUNK], dim, bits)
        out[a:a + _CHUNK] = lv[c.long()] * scale[a:a + _CHUNK, None].float()
    return out


def decode(codes: torch.Tensor, scale: torch.Tensor, dim: int, bits: int) -> torch.Tensor:
    """[n, B] uint8 codes, [n] float32 scales -> [n, D] float32 entries (``R^T`` of the rotated rows)."""
    return unrotate(decode_rotated(codes, scale, dim, bits)) if codes.shape[0] else \
        torch.zeros((0, dim), dtype=torch.float32, device=codes.device)


@dataclass(frozen=True)
class PackedCodebook:
    """A read-only view of a packed codebook's live entries (what ``GaussianView.codebook`` is for an
    ``intN`` codebook): ``codes`` [K, B] uint8, ``scale`` [K] float32, ``dim`` D, ``bits`` N.

    Readers that want float rows call :meth:`float` (a decoded [K, D] float32 copy); eq. 7 uses
    :func:`cosines` (``semantics.entry_similarity`` does) and never decodes the codebook."""

    codes: torch.Tensor
    scale: torch.Tensor
    dim: int
    bits: int

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.codes.shape[0]), int(self.dim))

    @property
    def ndim(self) -> int:
        return 2

    @property
    def device(self) -> torch.device:
        return self.codes.device

    def __len__(self) -> int:
        return int(self.codes.shape[0])

    def float(self) -> torch.Tensor:
        """[K, D] float32 decoded entries (a new tensor)."""
        return decode(self.codes, self.scale, self.dim, self.bits)

    def rows(self, ids: torch.Tensor) -> torch.Tensor:
        """[n] int64 ids -> [n, D] float32 decoded entries of those ids only."""
        ids = ids.to(self.codes.device, torch.int64)
        return decode(self.codes[ids], self.scale[ids], self.dim, self.bits)

    def nbytes(self) -> int:
        return self.codes.numel() + 4 * self.scale.numel()


@functools.cache
def _cosine_kernel(bits: int):
    """The numba kernel of :func:`cosines` for N = ``bits`` (a constant there, so the shifts fold):
    codes [K, B] uint8, scale [K] float32, lv [2^N] float32 levels, tt [Q, D] float32 rotated texts
    -> out [K, Q] float32.

    Each row is decoded into a [D] float32 buffer, 8 codes (N bytes) at a time from two 64-bit words,
    then dotted with every text (float32 sums in the order of the dimensions, whatever Q)."""
    mask = np.uint64((1 << bits) - 1)

    @numba.njit(parallel=True, fastmath=True, cache=True, nogil=True)
    def kernel(codes, scale, lv, tt, out):  # pragma: no cover - compiled
        k, q, d = codes.shape[0], tt.shape[0], tt.shape[1]
        nb = codes.shape[1]
        groups = d // 8
        for c in numba.prange((k + 31) // 32):
            vals = np.empty(d, np.float32)
            for r in range(c * 32, min(k, (c + 1) * 32)):
                for g in range(groups):
                    b0 = g * bits
                    lo = np.uint64(0)
                    for i in range(8):
                        lo |= np.uint64(codes[r, b0 + i]) << np.uint64(8 * i)
                    hi = np.uint64(0)
                    for i in range(bits - 8):
                        hi |= np.uint64(codes[r, b0 + 8 + i]) << np.uint64(8 * i)
                    for i in range(8):
                        o = i * bits
                        if o + bits <= 64:
                            v = (lo >> np.uint64(o)) & mask
                        elif o >= 64:
                            v = (hi >> np.uint64(o - 64)) & mask
                        else:
                            v = ((lo >> np.uint64(o)) | (hi << np.uint64(64 - o))) & mask
                        vals[g * 8 + i] = lv[v]
                for j in range(groups * 8, d):                      # D % 8 codes left: from 3 bytes each
                    o = j * bits
                    b = o >> 3
                    word = np.uint64(codes[r, b])
                    if b + 1 < nb:
                        word |= np.uint64(codes[r, b + 1]) << np.uint64(8)
                    if b + 2 < nb:
                        word |= np.uint64(codes[r, b + 2]) << np.uint64(16)
                    vals[j] = lv[(word >> np.uint64(o & 7)) & mask]
                for t in range(q):
                    acc = np.float32(0.0)
                    for j in range(d):
                        acc += vals[j] * tt[t, j]
                    out[r, t] = acc * scale[r]

    return kernel


def cosines(book: PackedCodebook, text: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """Eq. 7 on a packed codebook: ``book`` [K, D], unit ``text`` [Q, D] float32 -> [K, Q] float32.

    CPU: a numba kernel that decodes each row in registers (no [K, D] float copy; each text's sums do
    not depend on the batch it came in). Elsewhere (CUDA), or ``backend="torch"``: torch, decoding 256
    rows at a time."""
    k, q = book.shape[0], int(text.shape[0])
    tt = rotate(text.to(book.device, torch.float32))                              # [Q, D]
    if k == 0 or q == 0:
        return torch.zeros((k, q), dtype=torch.float32, device=book.device)
    if resolve_backend(backend, book.device) == "numba":
        out = np.empty((k, q), dtype=np.float32)
        _cosine_kernel(int(book.bits))(np.ascontiguousarray(book.codes.numpy()),
                                       np.ascontiguousarray(book.scale.numpy(), np.float32),
                                       _levels_np(int(book.bits)), np.ascontiguousarray(tt.numpy()), out)
        return torch.from_numpy(out)
    out = torch.empty((k, q), dtype=torch.float32, device=book.device)
    for a in range(0, k, _CHUNK):
        out[a:a + _CHUNK] = decode_rotated(book.codes[a:a + _CHUNK], book.scale[a:a + _CHUNK], book.dim,
                                           book.bits) @ tt.T
    return out
