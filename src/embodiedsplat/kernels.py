"""Sparse weighted sums over the sparse coefficient field (eq. 4 and eq. 8 of the paper).

Every Gaussian ``i`` holds ``S = L - 1`` live slots ``(idx[i, j], w[i, j])`` of codebook ids and raw
(not renormalised) weights; a slot is live iff its weight is > 0. Given any per-codebook-entry table
``table [K, Q]`` (cosines of the entries to Q texts, or per-entry class probabilities), the
per-Gaussian value is the renormalised sparse weighted sum (eq. 4 with eq. 8)::

    out[i, q] = sum_j w[i, j] * table[idx[i, j], q] / sum_j w[i, j]      (live slots j only)

and 0 for a Gaussian without any live slot. This is O(M S Q) work on O(M S) memory, so it is
bound by memory bandwidth; the two functions below never build ``[M, S, Q]`` and
:func:`sparse_weighted_argmax` never builds ``[M, Q]``.

Two back ends share one contract:

* ``"numba"`` (CPU): a loop over rows, float32 accumulation in registers, the renormalisation on
  the fly, float16 weights read as raw ``uint16`` bits and converted in-register (numba has no CPU
  float16), zero-copy views of contiguous torch CPU tensors. The one-column sum (a query) and the
  fused feature-softmax (classify) are serial ``nogil`` loops over a row range, run on
  ``numba.get_num_threads()`` plain threads (:func:`_run_rows`) and compiled per slot count S (the
  slot loop unrolled). The one-column sum takes 8 rows per SIMD step, one row per lane
  (:func:`_q1_block`); classify (Q <= 64, compiled per number of 8-column vectors) scores 8 rows
  at a time, transposes them and runs the softmax one row per lane (:func:`_softmax_blocks`; a table
  past 256 KiB is read as int16 codes, near-ties recomputed on the float32 table, so the labels do not
  change: :func:`sparse_softmax_max`); the
  fused select for 2-32 columns scores 8 rows per step with the sums in registers, a dead slot reading a
  zero table row instead of a select (:func:`_select_block`; a ragged end one row at a time,
  :func:`_select_row`). The other
  multi-column kernels are ``prange`` loops.
* ``"torch"`` (the reference; any device, the CUDA path): chunks of rows, one gather + ``addcmul``
  per slot, so the largest temporary is ``[chunk, Q]``.

``backend`` takes the engine's vocabulary (:mod:`embodiedsplat.backends`): ``"auto"`` (the default)
picks ``"numba"`` for CPU tensors and ``"torch"`` otherwise; ``None`` is accepted as ``"auto"``.

:func:`sparse_weighted_sum_select` fuses the sum with a per-column threshold test: it returns only
the entries at or above their column's threshold (and the positive count per column), for the
callers that need the best rows of each column and not the [M, Q] block.
"""

from __future__ import annotations

import itertools
import threading

import numba
import numpy as np
import torch

from .errors import SparseFieldError

from numba import njit, prange, types
from numba.core import cgutils
from numba.cpython.unsafe.numbers import trailing_zeros
from numba.extending import intrinsic, overload

from .backends import BACKENDS

__all__ = [
    "SparseFieldError",
    "available_backends",
    "sparse_weighted_argmax",
    "sparse_weighted_sum",
    "sparse_weighted_sum_select",
]

_TORCH_CHUNK_ELEMENTS = 1 << 23
"""Upper bound on elements of the per-chunk [rows, Q] temporary of the torch path (32 MB fp32)."""




def available_backends() -> tuple[str, ...]:
    """The concrete back ends (numba is a hard dependency, so both)."""
    return ("numba", "torch")


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------


def sparse_weighted_sum(
    idx: torch.Tensor,
    w: torch.Tensor,
    table: torch.Tensor,
    out: torch.Tensor | None = None,
    *,
    row_ids: torch.Tensor | None = None,
    backend: str | None = "auto",
) -> torch.Tensor:
    """Renormalised sparse weighted sum of table rows, per Gaussian (eq. 4 / eq. 8).

    Args:
        idx: [M, S] int32 (or int64, int16) codebook ids; ids of dead slots are ignored (any value).
        w: [M, S] float32 or float16 raw weights, or uint8 quantised ones (:mod:`embodiedsplat.quantized`);
            slot j of row i is live iff ``w[i, j] > 0``.
        table: [K, Q] float per-codebook-entry values (used as float32).
        out: optional [M, Q] (or [R, Q]) float32 tensor on the same device to write into (returned).
        row_ids: optional [R] int64 rows of ``idx`` to evaluate (any order), without copying them;
            the result is then [R, Q] (row r of it is Gaussian ``row_ids[r]``).
        backend: ``"auto"`` (numba on CPU, torch elsewhere; ``None`` means the same), ``"numba"`` or ``"torch"``.

    Returns:
        [M, Q] (or [R, Q]) float32: ``sum_j w_ij table[idx_ij] / sum_j w_ij`` over live slots; 0 for
        rows without a live slot.

    Raises:
        SparseFieldError: bad shapes / dtypes / devices, or a live slot whose id is outside [0, K).
    """
    idx, w, table = _check_inputs(idx, w, table)
    m, q = idx.shape[0], table.shape[1]
    ids = _NO_IDS
    if row_ids is not None:
        _check_row_ids(row_ids, table.device)
        if row_ids.numel() and (int(row_ids.min()) < 0 or int(row_ids.max()) >= m):
            raise SparseFieldError("row_ids", f"expected rows in [0, M = {m})")
    n_out = m if row_ids is None else int(row_ids.shape[0])
    if out is not None:
        _check_out(out, (n_out, q), table.device)
    backend = _pick_backend(backend, table.device)
    if backend == "torch" and row_ids is not None:
        idx, w = idx[row_ids], w[row_ids]
    elif row_ids is not None:
        ids = np.ascontiguousarray(row_ids.numpy())
    m = n_out
    if backend == "torch":
        res = _torch_sum(idx, w, table)
        if out is None:
            return res
        out.copy_(res)
        return out
    # numba: write straight into `out` when it is contiguous (zero copy), else into a buffer.
    target = out if out is not None and out.is_contiguous() else torch.empty((m, q), dtype=torch.float32)
    ii, ww, tt = _numpy_views(idx, w, table)
    dst = target.numpy()
    if m and q:
        if q == 1:
            bad = _sum_q1(ii, ww, np.ascontiguousarray(tt[:, 0]), ids, dst[:, 0], tt.shape[0])
        else:
            bad = _nb_sum(_slot_tag(ii.shape[1]), ii, ww, _padded_table(tt), ids, dst)
        _raise_on_bad_ids(bad, table.shape[0])
    if out is not None and target is not out:
        out.copy_(target)
        return out
    return target


def sparse_weighted_argmax(
    idx: torch.Tensor,
    w: torch.Tensor,
    table: torch.Tensor,
    *,
    backend: str | None = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Argmax over Q of :func:`sparse_weighted_sum`, fused: never materialises [M, Q].

    Args: as :func:`sparse_weighted_sum` (``table`` [K, Q], Q >= 1).

    Returns:
        labels: [M] int64, the first q maximising the renormalised sum; -1 for rows without a live slot.
        values: [M] float32, that maximum; 0 for rows without a live slot.
    """
    idx, w, table = _check_inputs(idx, w, table)
    if table.shape[1] == 0:
        raise SparseFieldError("table", f"got shape {tuple(table.shape)}, expected [K, Q] with Q >= 1")
    backend = _pick_backend(backend, table.device)
    if backend == "torch":
        return _torch_argmax(idx, w, table)
    m = idx.shape[0]
    labels = torch.empty(m, dtype=torch.int64)
    values = torch.empty(m, dtype=torch.float32)
    if m:
        ii, ww, tt = _numpy_views(idx, w, table)
        bad = _nb_argmax(_slot_tag(ii.shape[1]), ii, ww, _padded_table(tt), tt.shape[1], labels.numpy(), values.numpy())
        _raise_on_bad_ids(bad, table.shape[0])
    return labels, values


def sparse_weighted_sum_select(
    idx: torch.Tensor,
    w: torch.Tensor,
    table: torch.Tensor,
    thresholds: torch.Tensor,
    *,
    rows: tuple[int, int] | None = None,
    row_ids: torch.Tensor | None = None,
    capacity: int | None = None,
    backend: str | None = "auto",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The entries of :func:`sparse_weighted_sum` at or above their column's threshold, fused.

    ``out = sparse_weighted_sum(idx, w, table)[start:stop]`` is computed row by row (the same bits)
    and never stored; the entries with ``out[i, c] >= thresholds[c]`` are returned in row-major order
    (row ascending, then column ascending), with the positive entries counted per column. The numba
    path is one serial loop that releases the GIL: parallelise by calling it on disjoint ``rows``
    from several threads.

    Args:
        idx, w, table: as :func:`sparse_weighted_sum` (``table`` [K, Q]).
        thresholds: [Q] float32 per-column thresholds (``-inf`` keeps every entry; NaN keeps none).
        rows: ``(start, stop)`` with ``0 <= start <= stop <= M``: the rows evaluated (None: all).
        row_ids: [R] int64 ascending rows of ``idx`` to evaluate instead of all M (no gathered copy of
            the field); ``rows`` then indexes ``row_ids`` (``0 <= start <= stop <= R``).
        capacity: entries the output buffer holds at first (a hint; it grows as needed).
        backend: ``"auto"`` (numba on CPU, torch elsewhere; ``None`` means the same), ``"numba"`` or ``"torch"``.

    Returns:
        row_ids: [N] int64 absolute row indices of ``idx`` (in ``[start, stop)``, or among
            ``row_ids[start:stop]``), ascending.
        col_ids: [N] int64 column of each entry, ascending within a row.
        values: [N] float32 the renormalised sums ``out[row_ids, col_ids]``.
        n_pos: [Q] int64 entries > 0 per column over ``rows``.

    Raises:
        SparseFieldError: as :func:`sparse_weighted_sum`, and bad ``thresholds`` or ``rows``.
    """
    idx, w, table = _check_inputs(idx, w, table)
    m, q = idx.shape[0], table.shape[1]
    if not isinstance(thresholds, torch.Tensor) or thresholds.dim() != 1 or thresholds.shape[0] != q:
        got = tuple(thresholds.shape) if isinstance(thresholds, torch.Tensor) else type(thresholds).__name__
        raise SparseFieldError("thresholds", f"got {got}, expected a [Q] = [{q}] torch.Tensor")
    if not thresholds.dtype.is_floating_point:
        raise SparseFieldError("thresholds", f"got dtype {thresholds.dtype}, expected a floating dtype")
    n_eval = m
    if row_ids is not None:
        _check_row_ids(row_ids)  # any device: the torch path moves the slice it evaluates
        n_eval = int(row_ids.shape[0])
    start, stop = (0, n_eval) if rows is None else (int(rows[0]), int(rows[1]))
    if not 0 <= start <= stop <= n_eval:
        what = "R" if row_ids is not None else "M"
        raise SparseFieldError("rows", f"got ({start}, {stop}), expected 0 <= start <= stop <= {what} = {n_eval}")
    if row_ids is not None and stop > start:  # the rows evaluated: ascending, distinct, in range
        sel = row_ids[start:stop]
        if int(sel[0]) < 0 or int(sel[-1]) >= m or bool((sel[1:] <= sel[:-1]).any()):
            raise SparseFieldError("row_ids", f"expected ascending distinct rows in [0, M = {m})")
    thr = thresholds.detach().to(device=table.device, dtype=torch.float32)
    backend = _pick_backend(backend, table.device)
    if backend == "torch":
        if row_ids is not None:
            sel = row_ids[start:stop].to(idx.device)
            r, c, v, n_pos = _torch_select(idx[sel], w[sel], table, thr, 0)
            return sel[r], c, v, n_pos
        return _torch_select(idx[start:stop], w[start:stop], table, thr, start)
    empty = torch.empty(0, dtype=torch.int64)
    n_pos = torch.zeros(q, dtype=torch.int64)
    if stop == start or q == 0:
        return empty, empty.clone(), torch.empty(0, dtype=torch.float32), n_pos
    ii, ww, tt = _numpy_views(idx, w, table)
    th = np.ascontiguousarray(thr.numpy())
    ids = _NO_IDS if row_ids is None else np.ascontiguousarray(row_ids.numpy())
    cap = max(4 * q, 4096, int(capacity or 0))
    tag, n_vec = _slot_tag(ii.shape[1]), -(-q // _LANES)
    vtag = (0,) * n_vec
    # the row in registers (Q >= 2; a float16 weight needs the hardware conversion there)
    regs = (q >= 2 and n_vec <= _SELECT_REGISTER_VECTORS_MAX and ii.shape[1] > 0
            and (ww.dtype != np.uint16 or _NATIVE_HALF) and (tt.shape[0] + 1) * n_vec * _LANES < 2**31)
    tp = _select_table(tt) if regs else _padded_table(tt)
    parts, at, bad = [], start, 0
    while at < stop:  # a full buffer returns the row it stopped before; go on (with a bigger one)
        r_out, c_out, v_out = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.float32)
        end = min(stop, at + _SELECT_MAX_ROWS)  # the kernel counts positives in int32 lanes
        if regs:
            at, n, b = _nb_select_regs(tag, vtag, ii, ww, tp, q, th, ids, at, end, r_out, c_out, v_out, n_pos.numpy())
        else:
            at, n, b = _nb_select(tag, ii, ww, tp, q, th, ids, at, end, r_out, c_out, v_out, n_pos.numpy())
        bad += b
        parts.append((r_out[:n], c_out[:n], v_out[:n]))
        cap = cap * 4 if at < end else cap
    _raise_on_bad_ids(bad, table.shape[0])
    r, c, v = (np.concatenate(x) if len(parts) > 1 else x[0] for x in zip(*parts, strict=True))
    return torch.from_numpy(r), torch.from_numpy(c), torch.from_numpy(v), n_pos


# --------------------------------------------------------------------------------------------
# input checks and conversions
# --------------------------------------------------------------------------------------------


def _check_inputs(idx, w, table) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    for name, t in (("idx", idx), ("w", w), ("table", table)):
        if not isinstance(t, torch.Tensor):
            raise SparseFieldError(name, f"got {type(t).__name__}, expected a torch.Tensor")
        if t.dim() != 2:
            raise SparseFieldError(name, f"got shape {tuple(t.shape)}, expected 2-D")
    if idx.dtype not in (torch.int16, torch.int32, torch.int64):
        raise SparseFieldError("idx", f"got dtype {idx.dtype}, expected torch.int16, torch.int32 or torch.int64")
    if not (w.dtype.is_floating_point or w.dtype == torch.uint8):
        raise SparseFieldError("w", f"got dtype {w.dtype}, expected torch.float32, torch.float16 or torch.uint8 "
                                    "(quantised weights)")
    if not table.dtype.is_floating_point:
        raise SparseFieldError("table", f"got dtype {table.dtype}, expected a floating dtype")
    if tuple(w.shape) != tuple(idx.shape):
        raise SparseFieldError("w", f"got shape {tuple(w.shape)}, expected idx's shape {tuple(idx.shape)}")
    if idx.device != table.device or w.device != table.device:
        raise SparseFieldError(
            "table", f"devices differ: idx {idx.device}, w {w.device}, table {table.device}; expected one device"
        )
    if w.dtype not in (torch.float32, torch.float16, torch.uint8):
        w = w.float()
    table = table.detach().to(torch.float32).contiguous()  # [K, Q], small
    return idx.detach(), w.detach(), table


def _check_row_ids(row_ids, device: torch.device | None = None) -> None:
    """A [R] torch.int64 row list (on ``device`` when given); the value checks depend on the caller."""
    if not isinstance(row_ids, torch.Tensor) or row_ids.dim() != 1 or row_ids.dtype != torch.int64:
        got = (row_ids.dtype, tuple(row_ids.shape)) if isinstance(row_ids, torch.Tensor) else type(row_ids).__name__
        raise SparseFieldError("row_ids", f"got {got}, expected a [R] torch.int64 tensor")
    if device is not None and row_ids.device != device:
        raise SparseFieldError("row_ids", f"on {row_ids.device}, expected {device}")


def _check_out(out, shape: tuple[int, int], device: torch.device) -> None:
    if not isinstance(out, torch.Tensor) or out.dtype != torch.float32:
        got = out.dtype if isinstance(out, torch.Tensor) else type(out).__name__
        raise SparseFieldError("out", f"got {got}, expected a torch.float32 tensor")
    if tuple(out.shape) != shape or out.device != device:
        raise SparseFieldError(
            "out", f"got shape {tuple(out.shape)} on {out.device}, expected {list(shape)} on {device}"
        )


def _pick_backend(backend: str | None, device: torch.device) -> str:
    if backend is None or backend == "auto":
        return "numba" if device.type == "cpu" else "torch"
    if backend not in BACKENDS:
        raise SparseFieldError("backend", f"got {backend!r}, expected one of {BACKENDS}")
    if backend == "numba" and device.type != "cpu":
        raise SparseFieldError("backend", f"'numba' runs on CPU tensors only, got tensors on {device}")
    return backend


def _numpy_views(idx, w, table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zero-copy numpy views (a copy only for non-contiguous inputs); float16 weights as uint16 bits."""
    ii = np.ascontiguousarray(idx.numpy())  # [M, S] int32 / int64
    if w.dtype == torch.float16:
        ww = np.ascontiguousarray(w.numpy()).view(np.uint16)  # [M, S] raw binary16 bits
    else:
        ww = np.ascontiguousarray(w.numpy())  # [M, S] float32
    return ii, ww, table.numpy()  # table: [K, Q] float32 contiguous


def _raise_on_bad_ids(bad: int, k: int) -> None:
    if bad:
        raise SparseFieldError("idx", f"{int(bad)} live slot(s) hold codebook ids outside [0, {k})")


# --------------------------------------------------------------------------------------------
# torch back end (CUDA; CPU fallback)
# --------------------------------------------------------------------------------------------


def _torch_chunks(idx, w, table):
    """Yield (start, stop, acc [rows, Q] float32 un-normalised sums, wsum [rows] float32)."""
    m, s = idx.shape
    k, q = table.shape
    live_all = w > 0
    ids_all = idx.long()
    bad = int((live_all & ((ids_all < 0) | (ids_all >= k))).sum())
    _raise_on_bad_ids(bad, k)
    if k == 0:  # empty codebook and no live slot: gather from a dummy row with weight 0
        table = torch.zeros((1, q), dtype=torch.float32, device=table.device)
    rows = max(1, _TORCH_CHUNK_ELEMENTS // max(q, 1))
    for start in range(0, m, rows):
        stop = min(m, start + rows)
        live = live_all[start:stop]  # [r, S] bool
        wf = torch.where(live, w[start:stop].float(), 0.0)  # [r, S] float32
        ids = torch.where(live, ids_all[start:stop], 0)  # [r, S] int64, dead -> entry 0 (weight 0)
        acc = torch.zeros((stop - start, q), dtype=torch.float32, device=table.device)
        for j in range(s):  # S = L - 1 is tiny: one gather + fused multiply-add per slot
            acc.addcmul_(table.index_select(0, ids[:, j]), wf[:, j : j + 1])
        yield start, stop, acc, wf.sum(1)


def _torch_sum(idx, w, table) -> torch.Tensor:
    res = torch.empty((idx.shape[0], table.shape[1]), dtype=torch.float32, device=table.device)
    for start, stop, acc, wsum in _torch_chunks(idx, w, table):
        live = wsum > 0  # rows without live slots -> 0
        res[start:stop] = torch.where(live[:, None], acc / torch.where(live, wsum, 1.0)[:, None], 0.0)
    return res


def _torch_argmax(idx, w, table) -> tuple[torch.Tensor, torch.Tensor]:
    m = idx.shape[0]
    labels = torch.empty(m, dtype=torch.int64, device=table.device)
    values = torch.empty(m, dtype=torch.float32, device=table.device)
    for start, stop, acc, wsum in _torch_chunks(idx, w, table):
        best, arg = acc.max(1)  # argmax of the un-normalised sum = argmax of the normalised one
        live = wsum > 0
        labels[start:stop] = torch.where(live, arg, -1)
        values[start:stop] = torch.where(live, best / torch.where(live, wsum, 1.0), 0.0)
    return labels, values


def _torch_select(idx, w, table, thr, start):
    vals = _torch_sum(idx, w, table)                                     # [rows, Q]
    keep = vals >= thr                                                   # [rows, Q] bool
    r, c = keep.nonzero(as_tuple=True)                                   # row-major order
    return r + start, c, vals[r, c], (vals > 0).sum(0)


# --------------------------------------------------------------------------------------------
# numba back end (CPU)
# --------------------------------------------------------------------------------------------

_BLOCK = 1024
"""Rows per parallel work item of the multi-column numba kernels (amortises the scratch row)."""

_SELECT_MAX_ROWS = 1 << 30
"""Rows per _nb_select call at most (its per-column positive counts are int32)."""
_NO_IDS = np.empty(0, dtype=np.int64)
"""_nb_select's ``ids`` when rows are evaluated in order (no row list)."""

_LANES = 8
"""SIMD width (float32 lanes) of the explicit vector multiply-add; tables are padded to a multiple."""


def _padded_table(table: np.ndarray) -> np.ndarray:
    """[K, Q] float32 -> [K, QP] float32 C-contiguous, QP = Q rounded up to _LANES (zero padding)."""
    k, q = table.shape
    qp = -(-q // _LANES) * _LANES
    if qp == q:
        return np.ascontiguousarray(table)
    padded = np.zeros((k, qp), dtype=np.float32)
    padded[:, :q] = table
    return padded


from llvmlite import binding as _llvm_binding
from llvmlite import ir as _ir

# Hardware half -> float conversion (x86 F16C, or any aarch64); the arithmetic decode otherwise,
# so that LLVM never needs a soft-float runtime helper.
_HOST = _llvm_binding.get_host_cpu_features()
_NATIVE_HALF = bool(_HOST.get("f16c", False)) or "aarch64" in _llvm_binding.get_default_triple()

# Scale of a binary16 number by exponent field e: value = m * _HALF_SCALE[e] with
# m = mantissa (+1024 for normals); e = 0 is subnormal (2^-24), e = 31 inf / nan.
_HALF_SCALE = np.array(
    [2.0**-24] + [2.0 ** (e - 25) for e in range(1, 31)] + [np.inf], dtype=np.float32
)

@intrinsic
def _half_bits_native(typingctx, x):
    """uint16 binary16 bits -> float32 by LLVM ``fpext half`` (one vcvtph2ps)."""
    sig = types.float32(types.uint16)

    def codegen(context, builder, signature, args):
        return builder.fpext(builder.bitcast(args[0], _ir.HalfType()), _ir.FloatType())

    return sig, codegen

@njit(inline="always")
def _half_bits_arith(x):
    """uint16 binary16 bits -> float32, exact, without hardware support."""
    h = np.int32(x)
    e = (h >> 10) & 31
    frac = h & 1023
    mant = frac + 1024 if e != 0 else frac
    v = np.float32(mant) * _HALF_SCALE[e]
    if e == 31 and frac != 0:
        v = np.float32(np.nan)
    if h & 0x8000:
        v = -v
    return v

_U8_FLOAT = np.arange(256, dtype=np.float32)
"""[256] float32 uint8 weight -> float32, read by :func:`_weight_from` (passed as an argument: as a
global constant, or by an int -> float convert, the one-column kernel took ~40% more CPU)."""


def _weight_from(x, lut):  # pragma: no cover - replaced by the numba overload below
    raise NotImplementedError


@overload(_weight_from, inline="always")
def _weight_from_impl(x, lut):
    """:func:`_weight`, but a uint8 weight is read from ``lut`` [256] float32 (:data:`_U8_FLOAT`)."""
    if isinstance(x, types.Integer) and x.bitwidth == 8 and not x.signed:
        return lambda x, lut: lut[x]
    return lambda x, lut: _weight(x)


def _weight(x):  # pragma: no cover - replaced by the numba overload below
    raise NotImplementedError

@overload(_weight, inline="always")
def _weight_impl(x):
    """Weight as float32: a cast for float and uint8 (quantised) arrays, a binary16 decode for raw uint16 bits."""
    if isinstance(x, types.Float) or (isinstance(x, types.Integer) and x.bitwidth == 8 and not x.signed):
        return lambda x: np.float32(x)
    if isinstance(x, types.Integer) and x.bitwidth == 16 and not x.signed:
        if _NATIVE_HALF:
            return lambda x: _half_bits_native(x)
        return lambda x: _half_bits_arith(x)
    return None

@intrinsic
def _axpy_lanes(typingctx, acc, acc_off, tab, tab_off, wj):
    """acc.flat[acc_off : acc_off + 8] += wj * tab.flat[tab_off : tab_off + 8] as one <8 x float> op.

    Both arrays float32 C-contiguous, offsets in elements; the caller guarantees the bounds.
    (LLVM's loop vectoriser skips the short runtime-length loops over Q, hence explicit SIMD.)
    """
    sig = types.void(acc, acc_off, tab, tab_off, wj)

    def codegen(context, builder, signature, args):
        acc_v, a_off, tab_v, t_off, weight = args
        vty = _ir.VectorType(_ir.FloatType(), _LANES)
        i32 = _ir.IntType(32)
        a = context.make_array(signature.args[0])(context, builder, acc_v)
        t = context.make_array(signature.args[2])(context, builder, tab_v)
        a_ptr = builder.bitcast(builder.gep(a.data, [a_off]), vty.as_pointer())
        t_ptr = builder.bitcast(builder.gep(t.data, [t_off]), vty.as_pointer())
        splat = builder.insert_element(_ir.Constant(vty, _ir.Undefined), weight, _ir.Constant(i32, 0))
        splat = builder.shuffle_vector(splat, splat, _ir.Constant(_ir.VectorType(i32, _LANES), [0] * _LANES))
        prod = builder.fmul(builder.load(t_ptr, align=4), splat)
        builder.store(builder.fadd(builder.load(a_ptr, align=4), prod), a_ptr, align=4)
        return context.get_dummy_value()

    return sig, codegen

@intrinsic
def _scale_test_lanes(typingctx, acc, off, th, pos, inv):
    """For the 8 lanes at ``off``: ``acc *= inv`` (stored), ``pos -= (acc > 0)`` and returns whether
    any ``acc >= th`` (ordered compares: NaN is never kept nor positive). acc, th float32 and pos
    int32 C-contiguous, the caller guarantees the bounds. One <8 x float> op each."""
    sig = types.boolean(acc, off, th, pos, inv)

    def codegen(context, builder, signature, args):
        acc_v, o, th_v, pos_v, scale = args
        f8, i8x = _ir.VectorType(_ir.FloatType(), _LANES), _ir.VectorType(_ir.IntType(32), _LANES)
        i32 = _ir.IntType(32)

        def ptr(arr, ty, vty):
            a = context.make_array(ty)(context, builder, arr)
            return builder.bitcast(builder.gep(a.data, [o]), vty.as_pointer())

        a_ptr = ptr(acc_v, signature.args[0], f8)
        t_ptr = ptr(th_v, signature.args[2], f8)
        p_ptr = ptr(pos_v, signature.args[3], i8x)
        splat = builder.insert_element(_ir.Constant(f8, _ir.Undefined), scale, _ir.Constant(i32, 0))
        splat = builder.shuffle_vector(splat, splat, _ir.Constant(_ir.VectorType(i32, _LANES), [0] * _LANES))
        v = builder.fmul(builder.load(a_ptr, align=4), splat)
        builder.store(v, a_ptr, align=4)
        positive = builder.sext(builder.fcmp_ordered(">", v, _ir.Constant(f8, [0.0] * _LANES)), i8x)
        builder.store(builder.sub(builder.load(p_ptr, align=4), positive), p_ptr, align=4)
        keep = builder.bitcast(builder.fcmp_ordered(">=", v, builder.load(t_ptr, align=4)), _ir.IntType(_LANES))
        return builder.icmp_unsigned("!=", keep, _ir.Constant(_ir.IntType(_LANES), 0))

    return sig, codegen

_ROW_LANES = 8
"""Rows per step of the one-column kernel's vector blocks (one row per float32 lane)."""


@intrinsic
def _q1_block(typingctx, tag, idx, w, col, t0, out):
    """out[t0 : t0 + 8] = the renormalised sums of col over rows t0 .. t0 + 7 (one row per lane of an
    <8 x float>); returns the largest id of those rows as uint64, dead slots included.

    idx [M, S] int16/32/64 and w [M, S] f32|u16 (binary16 bits)|u8 C-contiguous, col [K] f32 (K >= 1),
    out [M] f32 C-contiguous; the caller guarantees t0 + 8 <= M. The 8 rows' S slots are one
    contiguous load, split into slot vectors by shuffles; the ids are clamped into [0, K) for the
    col reads: 8 scalar loads per slot, their ids stored to a stack slot and read back (an empty
    ``asm`` that takes its address keeps LLVM from turning that into lane extracts, which cost ~20%
    more on the uint8 caches; ``vgatherdps`` was slower still on AMD Zen 2). Per lane the
    arithmetic is the scalar loop's (``(0 + w0 c0) + w1 c1 ...``, a dead slot adding +0.0, then one
    division), so the bits are :func:`_nb_sum_q1`'s scalar rows'."""
    ok_w = isinstance(w.dtype, types.Float) and w.dtype.bitwidth == 32 or (
        isinstance(w.dtype, types.Integer) and not w.dtype.signed and w.dtype.bitwidth in (8, 16))
    if not (isinstance(idx.dtype, types.Integer) and idx.dtype.signed and ok_w and out.layout == "C"
            and idx.layout == "C" and w.layout == "C"):
        return None
    n_slots = tag.count
    sig = types.uint64(tag, idx, w, col, t0, out)

    def codegen(context, builder, signature, args):
        _, idx_v, w_v, col_v, t0_v, out_v = args
        ity, wty = signature.args[1].dtype, signature.args[2].dtype
        i32, i64, f32 = _ir.IntType(32), _ir.IntType(64), _ir.FloatType()
        lanes = _ROW_LANES
        ix = _ir.IntType(64 if ity.bitwidth == 64 else 32)          # id lane type
        f8, ivec, mask_ty = _ir.VectorType(f32, lanes), _ir.VectorType(ix, lanes), _ir.VectorType(i32, lanes)
        col_a = context.make_array(signature.args[3])(context, builder, col_v)
        km1 = builder.sub(builder.extract_value(col_a.shape, 0), _ir.Constant(i64, 1))
        km1 = builder.trunc(km1, ix) if ix.width < 64 else km1
        base = builder.mul(t0_v, _ir.Constant(i64, n_slots))

        def block(arr_v, arr_ty, elt):  # the rows' n_slots * lanes elements, one load
            a = context.make_array(arr_ty)(context, builder, arr_v)
            ptr = builder.bitcast(builder.gep(a.data, [base]), _ir.VectorType(elt, lanes * n_slots).as_pointer())
            return builder.load(ptr, align=1)

        ids = block(idx_v, signature.args[1], _ir.IntType(ity.bitwidth))
        wts = block(w_v, signature.args[2], f32 if isinstance(wty, types.Float) else _ir.IntType(wty.bitwidth))
        zero = _ir.Constant(f8, [0.0] * lanes)
        acc, wsum, top = zero, zero, _ir.Constant(ivec, [0] * lanes)
        spill = cgutils.alloca_once(builder, _ir.ArrayType(ix, lanes))   # the clamped ids, read as scalars
        spill_v = builder.bitcast(spill, ivec.as_pointer())
        km1s = builder.insert_element(_ir.Constant(ivec, _ir.Undefined), km1, _ir.Constant(i32, 0))
        km1s = builder.shuffle_vector(km1s, _ir.Constant(ivec, _ir.Undefined), _ir.Constant(mask_ty, [0] * lanes))
        for j in range(n_slots):
            pick = _ir.Constant(mask_ty, [r * n_slots + j for r in range(lanes)])
            e = builder.shuffle_vector(ids, _ir.Constant(ids.type, _ir.Undefined), pick)
            if ity.bitwidth < ix.width:
                e = builder.sext(e, ivec)
            wr = builder.shuffle_vector(wts, _ir.Constant(wts.type, _ir.Undefined), pick)
            if isinstance(wty, types.Float):
                wj = wr
            elif wty.bitwidth == 16:  # binary16 bits
                wj = builder.fpext(builder.bitcast(wr, _ir.VectorType(_ir.HalfType(), lanes)), f8)
            else:
                wj = builder.uitofp(wr, f8)
            wl = builder.select(builder.fcmp_ordered(">", wj, zero), wj, zero)   # dead: +0.0
            top = builder.select(builder.icmp_unsigned(">", e, top), e, top)
            ec = builder.select(builder.icmp_unsigned("<", e, km1s), e, km1s)
            builder.store(ec, spill_v, align=4)
            builder.asm(_ir.FunctionType(_ir.VoidType(), [spill_v.type]), "", "r,~{memory}", [spill_v], True)
            c = _ir.Constant(f8, _ir.Undefined)
            for r in range(lanes):
                at = builder.load(builder.gep(spill, [_ir.Constant(i32, 0), _ir.Constant(i32, r)]))
                at = builder.zext(at, i64) if ix.width < 64 else at
                c = builder.insert_element(c, builder.load(builder.gep(col_a.data, [at])), _ir.Constant(i32, r))
            acc = builder.fadd(acc, builder.fmul(wl, c))
            wsum = builder.fadd(wsum, wl)
        res = builder.select(builder.fcmp_ordered(">", wsum, zero), builder.fdiv(acc, wsum), zero)
        out_a = context.make_array(signature.args[5])(context, builder, out_v)
        builder.store(res, builder.bitcast(builder.gep(out_a.data, [t0_v]), f8.as_pointer()), align=4)
        for width in (4, 2, 1):
            sh = builder.shuffle_vector(top, top, _ir.Constant(mask_ty, [(r + width) % lanes for r in range(lanes)]))
            top = builder.select(builder.icmp_unsigned(">", sh, top), sh, top)
        top = builder.extract_element(top, _ir.Constant(i32, 0))
        return builder.zext(top, i64) if ix.width < 64 else top

    return sig, codegen


@njit(fastmath=False, cache=True, nogil=True)
def _nb_sum_q1(tag, idx, w, col, lut, ids, r0, r1, out):  # pragma: no cover - compiled
    """Rows r0..r1 of out [M] (or out [R] for row ids [R] when ids is not empty) = the renormalised
    sum of col [K] f32 (K >= 1) over the live slots of idx [M, S] int, w [M, S] f32|u16|u8
    (lut: :data:`_U8_FLOAT`).

    ``tag`` is ``(0,) * S``: its length is a compile-time constant, so the slot loop is unrolled
    (a run-time S loop cost ~2.5x here). Rows in order go 8 at a time through :func:`_q1_block`
    (one row per SIMD lane); listed rows and the last < 8 rows through the scalar loop, with the
    same bits. Branch-free: a dead slot adds +0.0 (the same bits as adding only the live ones), the
    id is clamped into [0, K) for the read. Returns an upper bound of the live ids (as uint64: a
    negative id is huge; the blocks count dead slots' ids too), so that a caller can tell whether
    any live id may be bad (and then counts them exactly)."""
    km1 = np.uint64(col.shape[0] - 1)
    listed = ids.shape[0] > 0
    top = np.uint64(0)
    t = r0
    if not listed:
        while t + _ROW_LANES <= r1:
            top = max(top, _q1_block(tag, idx, w, col, np.int64(t), out))
            t += _ROW_LANES
    for t in range(t, r1):
        i = ids[t] if listed else np.int64(t)
        acc = np.float32(0.0)
        wsum = np.float32(0.0)
        for j in range(len(tag)):
            wj = _weight_from(w[i, j], lut)
            live = wj > 0
            e = np.uint64(idx[i, j])
            top = max(top, e if live else np.uint64(0))
            x = wj * col[min(e, km1)]
            acc += x if live else np.float32(0.0)
            wsum += wj if live else np.float32(0.0)
        out[t] = acc / wsum if wsum > 0 else np.float32(0.0)
    return top


@njit(cache=True, nogil=True)
def _nb_count_bad(idx, w, k, ids):  # pragma: no cover - compiled
    """#live slots (w > 0) of idx [M, S] (rows ids [R] when not empty) with ids outside [0, k)."""
    n = ids.shape[0] if ids.shape[0] > 0 else idx.shape[0]
    bad = 0
    for t in range(n):
        i = ids[t] if ids.shape[0] > 0 else t
        for j in range(idx.shape[1]):
            if _weight(w[i, j]) > 0 and np.uint64(idx[i, j]) >= np.uint64(k):
                bad += 1
    return bad


_MIN_ROWS_PER_THREAD = 1 << 15
"""Rows below which :func:`_run_rows` does not start another thread (~100 us to start one)."""
_PIECES_PER_THREAD = 8
"""Pieces per thread that :func:`_run_rows` hands out (at least _MIN_ROWS_PER_THREAD / 4 rows each)."""


def _run_rows(kernel, n: int, head: tuple, tail: tuple, min_rows: int | None = None) -> list:
    """``kernel(*head, r0, r1, *tail)`` over rows [0, n) split in contiguous pieces, on threads.

    The kernels are serial ``nogil`` loops: the pieces run on ``numba.get_num_threads()`` threads
    (this one and short-lived others; the count a caller sets with ``numba.set_num_threads``, so the
    search's one-thread calls stay on one thread). Plain threads rather than numba's ``prange``:
    the parfor body compiled to ~2x the CPU time of the same loop serial (docs/performance.md), and
    numba's OpenMP pool resets the caller's torch thread count. Each thread takes the next of
    :data:`_PIECES_PER_THREAD` pieces per thread until none is left, so a thread that a busy core
    slows down takes fewer (with one piece per thread the call waited for the slowest).
    ``min_rows``: rows per thread at least (default :data:`_MIN_ROWS_PER_THREAD`; less for kernels
    whose rows cost more). Returns the kernels' return values, in row order."""
    min_rows = max(1, _MIN_ROWS_PER_THREAD if min_rows is None else int(min_rows))
    parts = max(1, min(numba.get_num_threads(), n // min_rows))
    if parts == 1:
        return [kernel(*head, 0, n, *tail)]
    pieces = max(parts, min(parts * _PIECES_PER_THREAD, n // max(1, min_rows // 4)))
    bounds = [n * p // pieces for p in range(pieces + 1)]
    res: list = [None] * pieces
    errors: list = []
    order = itertools.count()  # next() is atomic under the GIL

    def work() -> None:
        try:
            for p in order:
                if p >= pieces or errors:
                    return
                res[p] = kernel(*head, bounds[p], bounds[p + 1], *tail)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
            errors.append(exc)

    threads = [threading.Thread(target=work, daemon=True) for _ in range(1, parts)]
    for th in threads:
        th.start()
    work()
    for th in threads:
        th.join()
    if errors:
        raise errors[0]
    return res


def _slot_tag(s: int) -> tuple:
    """``(0,) * S``: the compile-time slot count of the unrolled kernels (one signature per S)."""
    return (0,) * int(s)


def _sum_q1(ii, ww, col, ids, dst, k: int) -> int:
    """[M] (or [R]) sums of one column into ``dst``; the #live slots with bad ids (0 when none)."""
    s = ii.shape[1]
    if s == 0:
        dst[:] = 0.0
        return 0
    c = col if k > 0 else np.zeros(1, np.float32)
    target = dst if dst.flags.c_contiguous else np.empty(dst.shape[0], np.float32)  # the blocks store 8 at a time
    tops = _run_rows(_nb_sum_q1, dst.shape[0], (_slot_tag(s), ii, ww, c, _U8_FLOAT, ids), (target,))
    if target is not dst:
        dst[:] = target
    if k > 0 and max(int(t) for t in tops) < k:
        return 0
    return int(_nb_count_bad(ii, ww, k, ids))


@njit(inline="always")
def _accumulate_row(tag, idx, w, table, i, acc, nbad):
    """acc [QP] = sum_j w[i, j] * table[idx[i, j]] over the live slots of row i (float32, 8 lanes at a
    time); returns the sum of live weights and counts live slots with an id outside [0, K) in nbad[0].
    ``tag`` is ``(0,) * S`` (:func:`_slot_tag`: S known at compile time, the slot loop unrolled).
    (A scalar return: a tuple return trips numba's parfor pass inside prange.)"""
    k, qp = table.shape
    for c in range(qp):
        acc[c] = 0.0
    wsum = np.float32(0.0)
    for j in range(len(tag)):
        wj = _weight(w[i, j])
        if wj > 0:
            e = idx[i, j]
            if np.uint64(e) < np.uint64(k):
                wsum += wj
                for c0 in range(0, qp, _LANES):
                    _axpy_lanes(acc, c0, table, e * qp + c0, wj)
            else:
                nbad[0] += 1
    return wsum

@njit(parallel=True, fastmath=False, cache=True, nogil=True)
def _nb_sum(tag, idx, w, table, ids, out):
    """idx [M, S] int, w [M, S] f32|u16, table [K, QP] f32 padded -> out [M, Q] f32 (Q <= QP), or
    out [R, Q] for rows ids [R] when ids is not empty; #bad."""
    m = out.shape[0]
    listed = ids.shape[0] > 0
    k, qp = table.shape
    q = out.shape[1]
    nblocks = (m + _BLOCK - 1) // _BLOCK
    bad = 0
    for b in prange(nblocks):
        acc = np.empty(qp, dtype=np.float32)  # [QP] scratch row, one per work item
        nbad = np.zeros(1, dtype=np.int64)
        for t in range(b * _BLOCK, min(m, (b + 1) * _BLOCK)):
            wsum = _accumulate_row(tag, idx, w, table, ids[t] if listed else np.int64(t), acc, nbad)
            inv = np.float32(1.0) / wsum if wsum > 0 else np.float32(0.0)
            for c in range(q):
                out[t, c] = acc[c] * inv
        bad += nbad[0]
    return bad

@njit(parallel=True, fastmath=False, cache=True, nogil=True)
def _nb_argmax(tag, idx, w, table, q, labels, values):
    """idx [M, S] int, w [M, S] f32|u16, table [K, QP] f32 padded, q <= QP real columns
    -> labels [M] i64, values [M] f32; returns #live slots with bad ids."""
    m, s = idx.shape
    k, qp = table.shape
    nblocks = (m + _BLOCK - 1) // _BLOCK
    bad = 0
    for b in prange(nblocks):
        acc = np.empty(qp, dtype=np.float32)
        nbad = np.zeros(1, dtype=np.int64)
        for i in range(b * _BLOCK, min(m, (b + 1) * _BLOCK)):
            wsum = _accumulate_row(tag, idx, w, table, i, acc, nbad)
            if wsum > 0:
                best = 0
                top = acc[0]
                for c in range(1, q):
                    if acc[c] > top:
                        top = acc[c]
                        best = c
                labels[i] = best
                values[i] = top / wsum
            else:
                labels[i] = -1
                values[i] = 0.0
        bad += nbad[0]
    return bad

def _lane_helpers(context, builder):
    f8 = _ir.VectorType(_ir.FloatType(), _LANES)
    i8x = _ir.VectorType(_ir.IntType(32), _LANES)
    i32 = _ir.IntType(32)

    def splat(v, ty=f8):
        x = builder.insert_element(_ir.Constant(ty, _ir.Undefined), v, _ir.Constant(i32, 0))
        return builder.shuffle_vector(x, x, _ir.Constant(_ir.VectorType(i32, _LANES), [0] * _LANES))

    def const(v, ty=f8):
        return _ir.Constant(ty, [float(np.float32(v)) if ty is f8 else int(v)] * _LANES)

    def lanes_ptr(arr, arr_ty, off):
        a = context.make_array(arr_ty)(context, builder, arr)
        return builder.bitcast(builder.gep(a.data, [off]), f8.as_pointer())

    def real_lanes(off, n_real):  # <8 x i1>: lane off + l < n_real
        lane = builder.add(splat(builder.trunc(off, i32), i8x), _ir.Constant(i8x, list(range(_LANES))))
        return builder.icmp_signed("<", lane, splat(builder.trunc(n_real, i32), i8x))

    return f8, i8x, i32, splat, const, lanes_ptr, real_lanes


@intrinsic
def _scaled_max_lanes(typingctx, acc, off, inv, q, top):
    """max(top, max over lanes c = off .. off + 7 with c < q of acc[c] * inv) as <8 x float> ops
    (the products are those of the scalar ``acc[c] * inv``; ordered compares)."""
    sig = types.float32(acc, off, inv, q, top)

    def codegen(context, builder, signature, args):
        acc_v, o, scale, n_real, best = args
        f8, i8x, i32, splat, const, lanes_ptr, real_lanes = _lane_helpers(context, builder)
        v = builder.fmul(builder.load(lanes_ptr(acc_v, signature.args[0], o), align=4), splat(scale))
        v = builder.select(real_lanes(o, n_real), v, splat(best))
        for width in (4, 2, 1):  # tree: lanes l and l + width
            sh = builder.shuffle_vector(v, v, _ir.Constant(_ir.VectorType(i32, _LANES),
                                                           [(l + width) % _LANES for l in range(_LANES)]))
            v = builder.select(builder.fcmp_ordered(">", sh, v), sh, v)
        m = builder.extract_element(v, _ir.Constant(i32, 0))
        return builder.select(builder.fcmp_ordered(">", m, best), m, best)

    return sig, codegen


@intrinsic
def _first_equal_lane(typingctx, acc, off, inv, q, top):
    """The first lane l (0..7) with off + l < q and acc[off + l] * inv == top, or 8 if none."""
    sig = types.int64(acc, off, inv, q, top)

    def codegen(context, builder, signature, args):
        acc_v, o, scale, n_real, best = args
        f8, i8x, i32, splat, const, lanes_ptr, real_lanes = _lane_helpers(context, builder)
        v = builder.fmul(builder.load(lanes_ptr(acc_v, signature.args[0], o), align=4), splat(scale))
        hit = builder.and_(builder.fcmp_ordered("==", v, splat(best)), real_lanes(o, n_real))
        bits = builder.zext(builder.bitcast(hit, _ir.IntType(_LANES)), i32)
        bits = builder.or_(bits, _ir.Constant(i32, 1 << _LANES))
        cttz = cgutils.get_or_insert_function(builder.module, _ir.FunctionType(i32, [i32, _ir.IntType(1)]),
                                              "llvm.cttz.i32")
        return builder.sext(builder.call(cttz, [bits, _ir.Constant(_ir.IntType(1), 0)]), _ir.IntType(64))

    return sig, codegen


_EXP2_POLY = (0.6931470036506653, 0.24022242426872253, 0.05550733581185341, 0.009671512991189957,
              0.001326472731307149)
"""c_1 .. c_5 of 2^r ~ 1 + c_1 r + ... + c_5 r^5 on |r| <= 1/2 (a minimax fit of the relative error,
float32 coefficients; by Horner steps in float32 the relative error is <= 1.7e-7, and 2^0 = 1 exactly)."""
_EXP2_POLY3 = (0.693282961845398, 0.2422109991312027, 0.055008891969919205)
"""A degree-3 fit of the same (relative error <= 1.02e-4 in float32 Horner steps; a degree-4 fit, 2.9e-6,
ran ~4% slower): the int16-table kernel's terms, whose scores are already only within the table's quantum
(:func:`quantization_bound`: T e ~ 1.3e-3 at paper scale)."""
_EXP2_LO = -125.0
"""Exponents below are clamped here (2^-125 ~ 2.4e-38: a term that small never changes a sum >= 1)."""
_EXP2_ROUND = 12582912.0
"""1.5 * 2^23: y + this, in float32, rounds y to the nearest integer n and holds n in its low mantissa bits."""
_LOG2E = 1.4426950408889634
_BLOCK_ROWS = 8
"""Rows per block of the fused feature-softmax kernel (:func:`_softmax_blocks`): one per float32 lane."""


def _exp2_vec(builder, y, poly=_EXP2_POLY):
    """<8 x float> 2^y for y <= 0 (a NaN lane gives garbage, never a trap): y clamped at :data:`_EXP2_LO`,
    n = round(y) and r = y - n (exact, |r| <= 1/2) by the :data:`_EXP2_ROUND` addition, 2^r by the
    degree-5 polynomial :data:`_EXP2_POLY` (``llvm.fmuladd`` Horner steps: fused where the CPU has FMA),
    and 2^n added to the exponent field as n << 23 (n >= -125: the result is a normal float).
    13 vector operations; relative error <= 1.7e-7; 2^0 = 1 exactly."""
    f8, i8x = _ir.VectorType(_ir.FloatType(), _LANES), _ir.VectorType(_ir.IntType(32), _LANES)

    def const(v, ty=f8):
        return _ir.Constant(ty, [float(np.float32(v)) if ty is f8 else int(v)] * _LANES)

    fma = cgutils.get_or_insert_function(builder.module, _ir.FunctionType(f8, [f8, f8, f8]),
                                         f"llvm.fmuladd.v{_LANES}f32")
    lo = const(_EXP2_LO)
    y = builder.select(builder.fcmp_ordered("<", y, lo), lo, y)
    t = builder.fadd(y, const(_EXP2_ROUND))
    r = builder.fsub(y, builder.fsub(t, const(_EXP2_ROUND)))
    p = const(poly[-1])
    for c in reversed(poly[:-1]):
        p = builder.call(fma, [p, r, const(c)])
    p = builder.call(fma, [p, r, const(1.0)])
    scale = builder.shl(builder.bitcast(t, i8x), const(23, i8x))  # the low 9 bits of t's bits are n
    return builder.bitcast(builder.add(builder.bitcast(p, i8x), scale), f8)


@intrinsic
def _exp2_terms(typingctx, acc, off, inv, top, ct, out):
    """out[0:8] = 2^(ct (acc[c] * inv - top)) for c = off .. off + 7 (:func:`_exp2_vec`): the terms of
    :func:`_softmax_blocks`'s sum, bit for bit, for the wide-table kernel. acc, out float32 C-contiguous,
    the caller guarantees the bounds."""
    sig = types.void(acc, off, inv, top, ct, out)

    def codegen(context, builder, signature, args):
        acc_v, o, scale, best, c, out_v = args
        f8, i8x, i32, splat, const, lanes_ptr, real_lanes = _lane_helpers(context, builder)
        s = builder.fmul(builder.load(lanes_ptr(acc_v, signature.args[0], o), align=4), splat(scale))
        val = _exp2_vec(builder, builder.fmul(builder.fsub(s, splat(best)), splat(c)))
        builder.store(val, lanes_ptr(out_v, signature.args[5], _ir.Constant(_ir.IntType(64), 0)), align=4)
        return context.get_dummy_value()

    return sig, codegen


@njit(inline="always")
def _softmax_row(tag, idx, w, table, q, ct, i, acc, terms, nbad, labels, values, o):
    """Row i of idx / w (table [K, QP] f32 padded, q <= QP real columns, ct = float32(T log2 e)) ->
    labels[o], values[o]: the first argmax of the row's scores (-1 without a live slot) and the largest of
    their softmax (0 without one); live slots with bad ids counted in nbad[0]. The scores are
    :func:`_nb_sum`'s (acc * 1 / wsum), the max and its first column by 8-lane compares, the terms
    2^(ct (s_c - max)) by :func:`_exp2_terms`, summed in column order, and 1 / that sum: the bits of
    :func:`_nb_softmax_rows` on a float32 table. ``acc``, ``terms``: [QP] f32 scratch."""
    qp = table.shape[1]
    wsum = _accumulate_row(tag, idx, w, table, i, acc, nbad)
    if wsum > 0:
        inv = np.float32(1.0) / wsum
        top = acc[0] * inv
        for c0 in range(0, qp, _LANES):
            top = _scaled_max_lanes(acc, c0, inv, q, top)
        best = 0
        for c0 in range(0, qp, _LANES):  # the first column scoring top: the scalar loop's argmax
            lane = _first_equal_lane(acc, c0, inv, q, top)
            if lane < _LANES:
                best = c0 + lane
                break
        for c0 in range(0, qp, _LANES):
            _exp2_terms(acc, c0, inv, top, ct, terms[c0:])
        total = terms[0]
        for c in range(1, q):
            total += terms[c]
        labels[o] = best
        values[o] = np.float32(1.0) / total
    else:
        labels[o] = -1
        values[o] = 0.0


@njit(fastmath=False, cache=True, nogil=True)
def _nb_softmax_max(tag, idx, w, table, q, temperature, r0, r1, labels, values):  # pragma: no cover - compiled
    """Rows r0..r1: idx [M, S] int, w [M, S] f32|u16|u8, table [K, QP] f32 padded, q <= QP real
    columns -> labels [M] i64 (first argmax of the row's scores, -1 without a live slot) and values
    [M] f32 (the largest of softmax(temperature * scores), 0 without a live slot); #live slots with
    bad ids. For any width (the tables past 8 * :data:`_ROW_VECTORS_MAX` columns); the same bits as
    :func:`_nb_softmax_rows` on a float32 table (:func:`_softmax_row`)."""
    k, qp = table.shape
    acc = np.empty(qp, dtype=np.float32)
    nbad = np.zeros(1, dtype=np.int64)
    terms = np.empty(qp, dtype=np.float32)
    ct = np.float32(np.float64(temperature) * _LOG2E)
    for i in range(r0, r1):
        _softmax_row(tag, idx, w, table, q, ct, i, acc, terms, nbad, labels, values, i)
    return nbad[0]


_ROW_VECTORS_MAX = 8
"""Largest number of 8-lane vectors per row (Q <= 64) of :func:`_nb_softmax_rows`; wider tables go
through :func:`_nb_softmax_max`."""


def _transpose8(builder, x):
    """8 <8 x float> rows -> their 8 columns (unpack, shuffle, 128-bit lane swaps: 24 shuffles)."""
    i32 = _ir.IntType(32)

    def shuf(a, b, mask):
        return builder.shuffle_vector(a, b, _ir.Constant(_ir.VectorType(i32, _LANES), mask))

    t = []
    for p in range(4):
        t += [shuf(x[2 * p], x[2 * p + 1], [0, 8, 1, 9, 4, 12, 5, 13]),
              shuf(x[2 * p], x[2 * p + 1], [2, 10, 3, 11, 6, 14, 7, 15])]
    lo, hi = [0, 1, 8, 9, 4, 5, 12, 13], [2, 3, 10, 11, 6, 7, 14, 15]
    u = [shuf(t[0], t[2], lo), shuf(t[0], t[2], hi), shuf(t[1], t[3], lo), shuf(t[1], t[3], hi),
         shuf(t[4], t[6], lo), shuf(t[4], t[6], hi), shuf(t[5], t[7], lo), shuf(t[5], t[7], hi)]
    y = [None] * _LANES
    for lane in range(4):
        y[lane] = shuf(u[lane], u[lane + 4], [0, 1, 2, 3, 8, 9, 10, 11])
        y[lane + 4] = shuf(u[lane], u[lane + 4], [4, 5, 6, 7, 12, 13, 14, 15])
    return y


class _SoftmaxIR:
    """The IR of :func:`_softmax_blocks` for one call: array pointers, K, the table's row stride."""

    def __init__(self, context, builder, ty, args, n_slots, n_vec):
        self.b, self.n_slots, self.n_vec = builder, n_slots, n_vec
        self.ity, self.wty, self.tty = ty["idx"].dtype, ty["w"].dtype, ty["table"].dtype
        tab = context.make_array(ty["table"])(context, builder, args["table"])
        self.k, self.stride, self.tp = builder.extract_value(tab.shape, 0), builder.extract_value(tab.shape, 1), tab.data
        self.ip = context.make_array(ty["idx"])(context, builder, args["idx"]).data
        self.wp = context.make_array(ty["w"])(context, builder, args["w"]).data
        self.lp = context.make_array(ty["labels"])(context, builder, args["labels"]).data
        self.vp = context.make_array(ty["values"])(context, builder, args["values"]).data
        self.q, self.ct = args["q"], args["ct"]
        # an int16 table (:func:`_quantized_table`): codes, converted in registers, summed by fused
        # multiply-adds; the scores are in quanta, ``ct`` is T log2(e) times the quantum, and rows whose top
        # two scores are within ``guard`` quanta are flagged for the exact float32 recompute
        self.quant = isinstance(self.tty, types.Integer)
        self.guard = args["guard"]
        self.tie_p = cgutils.alloca_once_value(builder, _ir.Constant(_ir.IntType(64), 0))
        i64 = _ir.IntType(64)
        # the last 8-column group is read at column q - 8 (NV >= 2: inside the row, its first
        # 8 NV - q lanes repeat the previous group and are masked), else at 0 (q <= 8: the slack)
        self.last = builder.sub(self.q, _ir.Constant(i64, 8)) if n_vec >= 2 else _ir.Constant(i64, 0)
        self.tp_last = builder.gep(self.tp, [self.last])
        self.f8 = _ir.VectorType(_ir.FloatType(), _LANES)
        self.i8x = _ir.VectorType(_ir.IntType(32), _LANES)

    def fabs(self):
        return cgutils.get_or_insert_function(self.b.module, _ir.FunctionType(self.f8, [self.f8]),
                                              f"llvm.fabs.v{_LANES}f32")

    def fma(self):
        return cgutils.get_or_insert_function(self.b.module, _ir.FunctionType(self.f8, [self.f8] * 3),
                                              f"llvm.fmuladd.v{_LANES}f32")

    def const(self, v, ty=None):
        ty = self.f8 if ty is None else ty
        return _ir.Constant(ty, [float(np.float32(v)) if ty is self.f8 else int(v)] * _LANES)

    def splat(self, v):
        i32 = _ir.IntType(32)
        x = self.b.insert_element(_ir.Constant(self.f8, _ir.Undefined), v, _ir.Constant(i32, 0))
        return self.b.shuffle_vector(x, x, _ir.Constant(_ir.VectorType(i32, _LANES), [0] * _LANES))

    def lanes(self, p, off):
        i64 = _ir.IntType(64)
        return self.b.bitcast(self.b.gep(p, [off if isinstance(off, _ir.Value) else _ir.Constant(i64, off)]),
                              self.f8.as_pointer())

    def _block_vector(self, p, r, ty):
        b, n = self.b, _BLOCK_ROWS * self.n_slots
        base = b.mul(r, _ir.Constant(_ir.IntType(64), self.n_slots))
        return b.load(b.bitcast(b.gep(p, [base]), _ir.VectorType(ty, n).as_pointer()), align=1), n

    def plain(self, r):
        """i1: rows r .. r+7 hold only ids in [0, K) (dead slots included) and weights >= 0 (no NaN), so
        their slots need neither a bounds test nor a max(w, 0)."""
        b = self.b
        bits = self.ity.bitwidth
        ids, n = self._block_vector(self.ip, r, _ir.IntType(bits))
        wide = _ir.IntType(max(32, bits))
        ids = b.sext(ids, _ir.VectorType(wide, n)) if bits < wide.width else ids  # negative: huge unsigned
        kk = b.trunc(self.k, wide) if wide.width < 64 else self.k
        kv = b.insert_element(_ir.Constant(_ir.VectorType(wide, n), _ir.Undefined), kk, _ir.Constant(_ir.IntType(32), 0))
        kv = b.shuffle_vector(kv, kv, _ir.Constant(_ir.VectorType(_ir.IntType(32), n), [0] * n))
        ok = b.icmp_unsigned("<", ids, kv)
        if not (isinstance(self.wty, types.Integer) and self.wty.bitwidth == 8):
            if isinstance(self.wty, types.Float):
                ws, _ = self._block_vector(self.wp, r, _ir.FloatType())
            else:  # binary16 bits
                ws, _ = self._block_vector(self.wp, r, _ir.IntType(16))
                ws = b.fpext(b.bitcast(ws, _ir.VectorType(_ir.HalfType(), n)), _ir.VectorType(_ir.FloatType(), n))
            ok = b.and_(ok, b.fcmp_ordered(">=", ws, _ir.Constant(_ir.VectorType(_ir.FloatType(), n), [0.0] * n)))
        return b.icmp_unsigned("==", b.bitcast(ok, _ir.IntType(n)), _ir.Constant(_ir.IntType(n), (1 << n) - 1))

    def score_row(self, r, i, plain, sc):
        """Row r + i: sc[8 NV i + c] = acc_c * (1 / wsum) (NaN without a live slot; the same bits as
        :func:`_nb_sum`'s, up to the sign of a zero: a dead or bad slot adds a zero), sc[64 NV + i] = wsum.
        Returns the row's #live slots with an id outside [0, K) (0 when ``plain``)."""
        b = self.b
        i64, i32, f32 = _ir.IntType(64), _ir.IntType(32), _ir.FloatType()
        zero32 = _ir.Constant(f32, 0.0)
        accs = [self.const(-0.0)] * self.n_vec
        wsum = self.const(-0.0)
        nbad = _ir.Constant(i64, 0)
        base = b.mul(b.add(r, _ir.Constant(i64, i)), _ir.Constant(i64, self.n_slots))
        for j in range(self.n_slots):
            at = b.add(base, _ir.Constant(i64, j))
            e = b.load(b.gep(self.ip, [at]))
            wj = b.load(b.gep(self.wp, [at]))
            if isinstance(self.wty, types.Integer) and self.wty.bitwidth == 16:  # binary16 bits
                wj = b.fpext(b.bitcast(wj, _ir.HalfType()), f32)
            elif isinstance(self.wty, types.Integer):
                wj = b.uitofp(wj, f32)
            if plain:  # 0 <= e < K < 2^31, w >= 0
                e = b.trunc(e, i32) if self.ity.bitwidth > 32 else (b.zext(e, i32) if self.ity.bitwidth < 32 else e)
                row = b.zext(b.mul(e, b.trunc(self.stride, i32), flags=["nuw", "nsw"]), i64)
            else:
                live = b.fcmp_ordered(">", wj, zero32)
                e = b.sext(e, i64) if self.ity.bitwidth < 64 else e
                inside = b.icmp_unsigned("<", e, self.k)
                nbad = b.add(nbad, b.zext(b.and_(live, b.not_(inside)), i64))
                wj = b.select(inside, b.select(live, wj, zero32), zero32)
                row = b.mul(b.select(inside, e, _ir.Constant(i64, 0)), self.stride)
            ws = self.splat(wj)
            wsum = b.fadd(wsum, ws)
            for v in range(self.n_vec):
                if v < self.n_vec - 1:
                    base_p, off = self.tp, b.add(row, _ir.Constant(i64, 8 * v))
                else:
                    base_p, off = self.tp_last, row
                if self.quant:  # 8 int16 codes -> float32 (exact), acc += t * w fused
                    i16x = _ir.VectorType(_ir.IntType(16), _LANES)
                    codes = b.load(b.bitcast(b.gep(base_p, [off]), i16x.as_pointer()), align=2)
                    t = b.sitofp(b.sext(codes, self.i8x), self.f8)
                    accs[v] = b.call(self.fma(), [t, ws, accs[v]])
                else:
                    t = b.load(self.lanes(base_p, off), align=4)
                    accs[v] = b.fadd(accs[v], b.fmul(t, ws))
        if self.quant:  # the sums as they are: the block's 8 weight sums scale them after the transpose
            for v in range(self.n_vec):
                b.store(accs[v], self.lanes(sc, 8 * (self.n_vec * i + v)), align=4)
        else:
            inv = b.fdiv(self.const(1.0), wsum)
            for v in range(self.n_vec):
                b.store(b.fmul(accs[v], inv), self.lanes(sc, 8 * (self.n_vec * i + v)), align=4)
        b.store(b.extract_element(wsum, _ir.Constant(i32, 0)), b.gep(sc, [_ir.Constant(i64, 64 * self.n_vec + i)]))
        return nbad

    def real(self, lane: int):
        """i1: lane ``lane`` of the last 8-column group holds a column of its own (not one of the
        previous group's, not one past q)."""
        i64 = _ir.IntType(64)
        if self.n_vec >= 2:  # column q - 8 + lane, repeated below 8 (NV - 1)
            return self.b.icmp_signed(">=", self.b.add(self.last, _ir.Constant(i64, lane)),
                                      _ir.Constant(i64, 8 * (self.n_vec - 1)))
        return self.b.icmp_signed("<", _ir.Constant(i64, lane), self.q)

    def softmax_steps(self, sc, r):
        """The softmax of :meth:`score_row`'s 8 rows, one row per lane, as a list of emitters (run in
        order; :func:`_softmax_blocks` spreads them between the next block's rows): the 8 x 8 transposes
        (a column past q becomes -inf: never the max), the max, the terms 2^(ct (s_c - max)) summed in
        column order, the first column equal to the max, and the stores."""
        b, nv = self.b, self.n_vec
        i64 = _ir.IntType(64)
        st = {"cols": [], "m": None}
        sump = cgutils.alloca_once(b, self.f8)

        def wsums():  # the 8 rows' weight sums
            return b.load(self.lanes(sc, 64 * nv), align=4)

        def transpose(v):
            def emit():
                y = _transpose8(b, [b.load(self.lanes(sc, 8 * (nv * i + v)), align=4) for i in range(_BLOCK_ROWS)])
                for lane in range(_LANES):
                    col = y[lane]
                    if v == nv - 1 and (nv >= 2 or lane > 0):
                        col = b.select(self.real(lane), col, self.const(-np.inf))
                    st["cols"].append(col)
                    m = st["m"]
                    st["m"] = col if m is None else b.select(b.fcmp_ordered(">", col, m), col, m)
            return emit

        def terms(c0, c1):
            def emit():
                for c in range(c0, c1):
                    def term(c=c):
                        if self.quant:  # (ct / wsum) (acc_c - acc_max) as one fused step, the shorter polynomial
                            if "nm" not in st:
                                st["cti"] = b.fmul(self.splat(self.ct), b.fdiv(self.const(1.0), wsums()))
                                st["nm"] = b.fmul(st["m"], b.fneg(st["cti"]))
                            val = _exp2_vec(b, b.call(self.fma(), [st["cols"][c], st["cti"], st["nm"]]), _EXP2_POLY3)
                        else:
                            val = _exp2_vec(b, b.fmul(b.fsub(st["cols"][c], st["m"]), self.splat(self.ct)))
                        b.store(val if c == 0 else b.fadd(b.load(sump), val), sump)
                    if c < 8 * (nv - 1) or (nv == 1 and c == 0):
                        term()
                    else:  # a repeated column or one past q adds nothing (the same branch in every block)
                        with b.if_then(self.real(c - 8 * (nv - 1))):
                            term()
            return emit

        def finish():
            m, lab = st["m"], self.const(0, self.i8x)
            i32 = _ir.IntType(32)
            last = b.insert_element(_ir.Constant(self.i8x, _ir.Undefined), b.trunc(self.last, i32), _ir.Constant(i32, 0))
            last = b.shuffle_vector(last, last, _ir.Constant(_ir.VectorType(i32, _LANES), [0] * _LANES))
            if self.quant:  # columns within guard of the max: one is the label, more (or none: NaN) a near-tie
                thr, cnt = b.fsub(m, b.fmul(self.splat(self.guard), wsums())), self.const(0, self.i8x)
            for c in reversed(range(8 * nv)):  # the last group's lane l is column last + l
                value = self.const(c, self.i8x) if c < 8 * (nv - 1) else b.add(last, self.const(c - 8 * (nv - 1), self.i8x))
                if self.quant:
                    near = b.fcmp_ordered(">=", st["cols"][c], thr)
                    cnt = b.sub(cnt, b.sext(near, self.i8x))
                else:
                    near = b.fcmp_ordered("==", st["cols"][c], m)
                lab = b.select(near, value, lab)
            # an opaque copy: else LLVM widens the whole select chain to the store's int64 (4 more ops a column)
            lab = b.asm(_ir.FunctionType(self.i8x, [self.i8x]), "", "=x,0", [lab], side_effect=False)
            conf = b.fdiv(self.const(1.0), b.load(sump))
            has = b.fcmp_ordered(">", b.load(self.lanes(sc, 64 * nv), align=4), self.const(0.0))
            if self.quant:  # also |max| past any code sum (an overflowed weight): the exact recompute
                top = b.fmul(self.const(_QUANT_SCORE_MAX), wsums())
                sane = b.and_(b.fcmp_ordered("<", b.call(self.fabs(), [m]), top),
                              b.fcmp_ordered("<", b.call(self.fabs(), [st["cti"]]), self.const(3e38)))
                tie = b.and_(has, b.or_(b.icmp_signed("!=", cnt, self.const(1, self.i8x)), b.not_(sane)))
                b.store(b.zext(b.bitcast(tie, _ir.IntType(_LANES)), i64), self.tie_p)
            l64 = _ir.VectorType(i64, _LANES)
            b.store(b.sext(b.select(has, lab, self.const(-1, self.i8x)), l64),
                    b.bitcast(b.gep(self.lp, [r]), l64.as_pointer()), align=8)
            b.store(b.select(has, conf, self.const(0.0)), b.bitcast(b.gep(self.vp, [r]), self.f8.as_pointer()), align=4)

        return [transpose(v) for v in range(nv)] + [terms(c, min(c + 2, 8 * nv)) for c in range(0, 8 * nv, 2)] + [finish]


@intrinsic
def _softmax_blocks(typingctx, tag, vtag, idx, w, table, q, ct, guard, labels, values, rn, scn, rc, scc):
    """One step of :func:`_nb_softmax_rows`: the scores of rows rn .. rn+7 of idx / w into the scratch
    scn (:meth:`_SoftmaxIR.score_row`), interleaved with the softmax of the 8 rows whose scores scc
    holds into labels / values [rc : rc + 8] (:meth:`_SoftmaxIR.softmax_steps`), so that the softmax's
    arithmetic runs while the next rows' table reads wait on memory (an int16 table, in L2: the 8 rows'
    scores, then the softmax; interleaved, LLVM spilled more and it ran 8% slower). ``tag`` (0,) * S, ``vtag`` (0,) *
    NV (compile time). Returns ``256 * n + tie``: n = rn's rows' #live slots with ids outside [0, K); tie
    (an int16 ``table``, else 0) = bit l set when row rc + l is a near-tie to recompute exactly. A block of
    plain rows (:meth:`_SoftmaxIR.plain`, the common case) takes a branch-free path. (Called from one place:
    each call site of an intrinsic is its own copy of the code, and this one is large.)"""
    n_slots, n_vec = tag.count, vtag.count
    if not (1 <= n_vec <= _ROW_VECTORS_MAX and table.layout == idx.layout == w.layout == "C"
            and (not isinstance(w.dtype, types.Float) or w.dtype.bitwidth == 32)
            and (table.dtype == types.float32 or table.dtype == types.int16)):
        return None
    names = ("tag", "vtag", "idx", "w", "table", "q", "ct", "guard", "labels", "values", "rn", "scn", "rc", "scc")
    sig = types.int64(tag, vtag, idx, w, table, q, ct, guard, labels, values, rn, scn, rc, scc)

    def codegen(context, builder, signature, args):
        a, ty = dict(zip(names, args)), dict(zip(names, signature.args))
        cx = _SoftmaxIR(context, builder, ty, a, n_slots, n_vec)
        i64 = _ir.IntType(64)
        scn = context.make_array(ty["scn"])(context, builder, a["scn"]).data
        scc = context.make_array(ty["scc"])(context, builder, a["scc"]).data
        rn, rc, zero = a["rn"], a["rc"], _ir.Constant(i64, 0)
        plain = cx.plain(rn)
        bad_p = cgutils.alloca_once_value(builder, zero)

        def scores(is_plain, steps):
            per = -(-len(steps) // _BLOCK_ROWS)
            nbad = zero
            for i in range(_BLOCK_ROWS):
                nbad = builder.add(nbad, cx.score_row(rn, i, is_plain, scn))
                if not cx.quant:
                    for step in steps[per * i: per * (i + 1)]:
                        step()
            if cx.quant:  # not interleaved (see the doc)
                for step in steps:
                    step()
            builder.store(nbad, bad_p)

        with builder.if_else(plain, likely=True) as (fast, slow):
            with fast:
                scores(True, cx.softmax_steps(scc, rc))
            with slow:
                scores(False, cx.softmax_steps(scc, rc))
        return builder.or_(builder.shl(builder.load(bad_p), _ir.Constant(i64, 8)), builder.load(cx.tie_p))

    return sig, codegen


@njit(fastmath=False, cache=True, nogil=True)
def _nb_softmax_rows(tag, vtag, idx, w, table, q, temperature, r0, r1, labels, values):  # pragma: no cover - compiled
    """:func:`_nb_softmax_max` (the same bits) for 8 (NV - 1) < q <= 8 NV = 8 len(vtag) <= 64 columns:
    rows in blocks of 8, one row per SIMD lane for the softmax (:func:`_softmax_blocks`). ``table``
    [K, QS] f32 C-contiguous with q <= QS (the last 8-column group is read at column q - 8, so a row
    reads exactly its first q floats); when q < 8, 8 - QS floats must be readable past its end
    (:func:`_row_table`). A tail of < 8 rows runs as a block of copied rows (dead padding rows),
    so a row's result does not depend on the row range. Returns #live slots with bad ids."""
    n_vec, n_slots = len(vtag), idx.shape[1]
    sa = np.zeros(72 * n_vec, dtype=np.float32)  # [8 rows x 8 NV] scores, then [8] weight sums
    sb = np.zeros(72 * n_vec, dtype=np.float32)
    ct = np.float32(np.float64(temperature) * _LOG2E)
    qq = np.int64(q)
    full = (r1 - r0) // _BLOCK_ROWS
    tail = (r1 - r0) - _BLOCK_ROWS * full
    ti = np.zeros((_BLOCK_ROWS, n_slots), dtype=idx.dtype)  # the tail's rows (then dead rows), or a dummy
    tw = np.zeros((_BLOCK_ROWS, n_slots), dtype=w.dtype)
    ti[:tail] = idx[r1 - tail : r1]
    tw[:tail] = w[r1 - tail : r1]
    tl = np.empty(_BLOCK_ROWS, dtype=np.int64)
    tv = np.empty(_BLOCK_ROWS, dtype=np.float32)
    blocks = full + (1 if tail else 0)
    bad = 0
    for s in range(blocks + 1):  # block s scored while block s - 1's softmax runs (dummies at both ends)
        if s < full:
            src_i, src_w, rn = idx, w, np.int64(r0 + _BLOCK_ROWS * s)
        else:
            src_i, src_w, rn = ti, tw, np.int64(0)
        if 1 <= s <= full:
            dst_l, dst_v, rc = labels, values, np.int64(r0 + _BLOCK_ROWS * (s - 1))
        else:
            dst_l, dst_v, rc = tl, tv, np.int64(0)
        ret = _softmax_blocks(tag, vtag, src_i, src_w, table, qq, ct, np.float32(0.0), dst_l, dst_v, rn, sa, rc, sb)
        if s < blocks:
            bad += ret >> 8
        sa, sb = sb, sa
    labels[r1 - tail : r1] = tl[:tail]
    values[r1 - tail : r1] = tv[:tail]
    return bad


@njit(fastmath=False, cache=True, nogil=True)
def _recompute_rows(tag, idx, w, exact, q, temperature, r, tie, labels, values):  # pragma: no cover - compiled
    """Rows r + l for the bits l of ``tie``: :func:`_softmax_row` on the float32 table ``exact`` [K, QP]
    (padded), into labels / values [r + l] (bad ids are counted by the caller's pass)."""
    acc = np.empty(exact.shape[1], dtype=np.float32)
    terms = np.empty(exact.shape[1], dtype=np.float32)
    nb = np.zeros(1, dtype=np.int64)
    ct = np.float32(np.float64(temperature) * _LOG2E)
    for lane in range(_BLOCK_ROWS):
        if (tie >> lane) & 1:
            _softmax_row(tag, idx, w, exact, q, ct, r + lane, acc, terms, nb, labels, values, r + lane)


@njit(fastmath=False, cache=True, nogil=True)
def _nb_softmax_rows_int16(tag, vtag, idx, w, codes, q, ct, guard, exact, temperature, r0, r1, labels,
                           values):  # pragma: no cover - compiled
    """:func:`_nb_softmax_rows` on an int16 table (:func:`_quantized_table`: ``codes`` [K, Q] of quantum
    d, 8 readable codes past the end; ``ct`` = float32(T log2(e) d)): the scores are in quanta, and a row
    whose top two are within ``guard`` quanta of each other (or that overflowed) is recomputed by
    :func:`_recompute_rows` on ``exact`` ([K, QP] the float32 table, padded), so every label is the float32
    kernel's. Returns #live slots with bad ids."""
    n_vec, n_slots = len(vtag), idx.shape[1]
    sa = np.zeros(72 * n_vec, dtype=np.float32)
    sb = np.zeros(72 * n_vec, dtype=np.float32)
    qq = np.int64(q)
    full = (r1 - r0) // _BLOCK_ROWS
    tail = (r1 - r0) - _BLOCK_ROWS * full
    ti = np.zeros((_BLOCK_ROWS, n_slots), dtype=idx.dtype)
    tw = np.zeros((_BLOCK_ROWS, n_slots), dtype=w.dtype)
    ti[:tail] = idx[r1 - tail : r1]
    tw[:tail] = w[r1 - tail : r1]
    tl = np.empty(_BLOCK_ROWS, dtype=np.int64)
    tv = np.empty(_BLOCK_ROWS, dtype=np.float32)
    blocks = full + (1 if tail else 0)
    bad = 0
    for s in range(blocks + 1):
        if s < full:
            src_i, src_w, rn = idx, w, np.int64(r0 + _BLOCK_ROWS * s)
        else:
            src_i, src_w, rn = ti, tw, np.int64(0)
        if 1 <= s <= full:
            dst_l, dst_v, rc = labels, values, np.int64(r0 + _BLOCK_ROWS * (s - 1))
        else:
            dst_l, dst_v, rc = tl, tv, np.int64(0)
        ret = _softmax_blocks(tag, vtag, src_i, src_w, codes, qq, ct, guard, dst_l, dst_v, rn, sa, rc, sb)
        if s < blocks:
            bad += ret >> 8
        tie = ret & 255
        if tie:  # block s - 1's near-ties (never a dummy's: its rows are dead)
            if s <= full:
                _recompute_rows(tag, idx, w, exact, qq, temperature, rc, tie, labels, values)
            else:
                _recompute_rows(tag, ti, tw, exact, qq, temperature, np.int64(0), tie, tl, tv)
        sa, sb = sb, sa
    labels[r1 - tail : r1] = tl[:tail]
    values[r1 - tail : r1] = tv[:tail]
    return bad


def _row_table(tt: np.ndarray) -> np.ndarray:
    """[K, Q] float32 -> a C-contiguous [K, Q] copy with 8 readable floats past its end (zeros): the
    table of :func:`_nb_softmax_rows` without padding columns (20 classes: 80-byte rows, not 96)."""
    k, q = tt.shape
    buf = np.zeros(max(k, 1) * q + _LANES, dtype=np.float32)  # K = 0: a bad slot's clamped read of row 0 stays inside
    rows = buf[: k * q].reshape(k, q)
    rows[:] = tt
    return rows


_QUANT_CODE_MAX = 32767
"""Largest |code| of :func:`_quantized_table` (int16)."""
_QUANT_SCORE_MAX = 65536.0
"""A quantised score past this (in quanta; a real one is <= _QUANT_CODE_MAX) means an overflowed sum."""
_QUANT_GUARD_MAX = 2.0
"""A quantised table whose near-tie guard would exceed this many quanta (rows nearly constant across
columns, so rounding dominates) is not used: the float32 kernel runs instead."""
_EXACT_TABLE_BYTES = 1 << 18
"""``quantize=None``: float32 tables up to this size (256 KiB, half the L2 of a small core) run as they
are; larger ones (20 classes: K > 3,276 entries) are quantised to int16 (half the bytes)."""


@njit(cache=True, nogil=True)
def _nb_quantize_rows(tt, codes, exact):  # pragma: no cover - compiled
    """tt [K, Q] float32 -> codes [K, Q] int16 = round((t - mid_k) / d), mid_k the midpoint of row k's
    range, d = R / (2 * 32767), R the largest row range, and exact [K, QP] = tt zero-padded (one pass
    over tt for both copies); returns (d, R, max |t|) as float64 (d = 0: no codes written)."""
    k, q = tt.shape
    mids = np.empty(k, dtype=np.float64)
    r = 0.0
    tmax = 0.0
    for i in range(k):
        lo, hi = np.float64(tt[i, 0]), np.float64(tt[i, 0])
        for c in range(q):
            v = tt[i, c]
            exact[i, c] = v
            lo, hi = min(lo, np.float64(v)), max(hi, np.float64(v))
        for c in range(q, exact.shape[1]):
            exact[i, c] = 0.0
        mids[i] = 0.5 * (lo + hi)
        r = max(r, hi - lo)
        tmax = max(tmax, abs(lo), abs(hi))
    if not r > 0:
        return 0.0, r, tmax
    d = r / (2.0 * _QUANT_CODE_MAX)
    inv = 1.0 / d
    for i in range(k):
        for c in range(q):
            x = np.rint((np.float64(tt[i, c]) - mids[i]) * inv)
            codes[i, c] = np.int16(min(max(x, -_QUANT_CODE_MAX), _QUANT_CODE_MAX))
    return d, r, tmax


def _quantized_table(tt: np.ndarray, n_slots: int):
    """The int16 table of :func:`_nb_softmax_rows` for ``tt`` [K, Q] float32 (finite), or None.

    Each entry k is stored as codes q_kc = round((t_kc - mid_k) / d), |q| <= 32767, one quantum d for
    the table (the largest row range / 65534): |q_kc d - (t_kc - mid_k)| <= d / 2. The per-entry shift
    mid_k is never added back: a Gaussian's scores are a weighted mean of its entries' rows (weights
    summing to 1), so it moves all Q scores of a row alike, which changes neither their softmax nor
    their argmax. Returns ``(codes [K, Q] int16 with 8 readable codes past the end, d, guard, e, exact)``
    (exact: ``tt`` padded to [K, QP], :func:`_padded_table`'s, for the recompute):
    ``guard`` (quanta) bounds how far two quantised score differences can be from the float32 kernel's
    (d / 2 per score from the codes, plus both kernels' float32 rounding over S slots and the
    renormalisation, plus the rounding of the compare), so a row whose top two quantised scores are more
    than ``guard`` apart has the float32 kernel's label; ``e`` (:func:`quantization_bound`). None when
    the table is constant along every row (one column) or its guard would exceed :data:`_QUANT_GUARD_MAX`."""
    k, q = tt.shape
    buf = np.zeros(max(k, 1) * q + _LANES, dtype=np.int16)
    codes = buf[: k * q].reshape(k, q)
    exact = np.empty((k, -(-q // _LANES) * _LANES), dtype=np.float32)
    d, r, tmax = _nb_quantize_rows(tt, codes, exact)
    if not d > 0:
        return None
    n = 2 * n_slots + 4                       # roundings on a score's path: products, sums, 1 / wsum, scale
    gamma = n * 2.0**-24 / (1 - n * 2.0**-24)
    guard = 1.0 + 2 * gamma * (_QUANT_CODE_MAX + tmax / d)
    guard = 1.01 * guard + 2.0**-24 * (_QUANT_SCORE_MAX + guard) * 4   # the compare's threshold rounding
    if guard > _QUANT_GUARD_MAX:
        return None
    return codes, d, guard, d + (gamma + 2.0**-24) * r, exact   # e: + the rounding of ct max in the terms


def quantization_bound(table: torch.Tensor, n_slots: int) -> float | None:
    """e such that the confidences :func:`sparse_softmax_max` gives on the int16 copy of ``table`` [K, Q]
    (rows of ``n_slots`` slots) satisfy ``|ln conf - ln p| <= temperature * e + 1.1e-4``, p the float64
    softmax of the float64 scores; None when it would not quantise this table. e = d + gamma R: d the
    quantum (each quantised score is within d / 2 of the exact one up to a shift common to the row, so
    a difference of two within d), R the largest row range, gamma the float32 rounding over the slots;
    1.1e-4 covers the terms' degree-3 polynomial (:data:`_EXP2_POLY3`) and the last roundings."""
    tt = np.ascontiguousarray(table.detach().to(torch.float32).cpu().numpy())
    if tt.ndim != 2 or tt.shape[1] < 2 or not np.isfinite(tt).all():
        return None
    got = _quantized_table(tt, int(n_slots))
    return None if got is None else float(got[3])


def sparse_softmax_max(
    idx: torch.Tensor, w: torch.Tensor, table: torch.Tensor, temperature: float, quantize: bool | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Labels and confidences of ``softmax(temperature * sparse_weighted_sum(idx, w, table))``, fused
    on CPU: never materialises [M, Q] (the feature-softmax rule of ``semantics.classify``).

    Args: ``idx`` [M, S], ``w`` [M, S], ``table`` [K, Q] (Q >= 1) as :func:`sparse_weighted_sum`, CPU.
    ``quantize``: score rows on an int16 copy of the table (:func:`_quantized_table`; half the bytes,
    so a 20-class table of a paper-scale codebook stays in L2). None (default): when the float32
    table is larger than 256 KiB (:data:`_EXACT_TABLE_BYTES`) and 2 <= Q <= 64. The labels are the
    same either way: a row whose top two quantised scores are within the quantisation guard is
    recomputed on the float32 table. Only the confidences differ (:func:`quantization_bound`).

    Returns:
        labels: [M] int64, the first q with the largest score (the softmax is monotonic; the scores
            are :func:`sparse_weighted_sum`'s bits); -1 for rows without a live slot.
        values: [M] float32, the largest class probability ``1 / sum_c 2^(ct (s_c - s_max))``,
            ct = float32(temperature log2 e), each term within 1.7e-7 (relative) of its exact value;
            quantised: the scores s_c are the int16 table's, so ``|ln value - ln p| <= T e + 1.1e-4``
            for the float64 softmax p (e = :func:`quantization_bound`; 20 classes on the paper-scale
            bench: e = 1.27e-5, so within 0.14% at T = 100); 0 for rows without a live slot.
    """
    idx, w, table = _check_inputs(idx, w, table)
    if table.shape[1] == 0:
        raise SparseFieldError("table", f"got shape {tuple(table.shape)}, expected [K, Q] with Q >= 1")
    if table.device.type != "cpu":
        raise SparseFieldError("table", f"on {table.device}, expected CPU tensors "
                                        "(the torch path is semantics.classify's)")
    if quantize not in (None, True, False):
        raise SparseFieldError("quantize", f"got {quantize!r}, expected None, True or False")
    m = idx.shape[0]
    labels = torch.empty(m, dtype=torch.int64)
    values = torch.empty(m, dtype=torch.float32)
    if m:
        ii, ww, tt = _numpy_views(idx, w, table)
        k, q = tt.shape
        n_vec = -(-q // _LANES)
        temp = np.float32(temperature)
        if ii.shape[1] and n_vec <= _ROW_VECTORS_MAX:  # 8 rows per block, one per lane
            if quantize is None:
                quantize = tt.nbytes > _EXACT_TABLE_BYTES
            quant = _quantized_table(tt, ii.shape[1]) if quantize and q >= 2 and np.isfinite(tt).all() else None
            tags = (_slot_tag(ii.shape[1]), _slot_tag(n_vec))
            if quant is None:
                kernel, head = _nb_softmax_rows, tags + (ii, ww, _row_table(tt), q, temp)
            else:
                codes, d, guard, _, exact = quant
                kernel = _nb_softmax_rows_int16
                head = tags + (ii, ww, codes, q, np.float32(np.float64(temp) * _LOG2E * d), np.float32(guard),
                               exact, temp)
        else:
            kernel, head = _nb_softmax_max, (_slot_tag(ii.shape[1]), ii, ww, _padded_table(tt), q, temp)
        bad = sum(_run_rows(kernel, m, head, (labels.numpy(), values.numpy())))
        _raise_on_bad_ids(bad, table.shape[0])
    return labels, values



@njit(fastmath=False, cache=True, nogil=True)
def _nb_select(tag, idx, w, table, q, thr, ids, start, stop, rows_out, cols_out, vals_out, n_pos):
    """Rows start..stop of _nb_sum's output (or rows ids[start..stop] when ids [R] is not empty),
    entries >= thr [Q] into *_out [cap] (row-major), the positives into n_pos [Q] (accumulated).
    Stops before a row that might not fit. The same bits as _nb_sum (and as _nb_sum_q1 for Q = 1).
    Returns (the position it stopped before, entries written, #live slots with bad ids)."""
    k, qp = table.shape
    cap = rows_out.shape[0]
    acc = np.empty(qp, dtype=np.float32)
    nbad = np.zeros(1, dtype=np.int64)
    th = np.empty(qp, dtype=np.float32)  # padded to QP lanes
    pos = np.zeros(qp, dtype=np.int32)   # per-row test below is explicit SIMD
    for c in range(qp):
        th[c] = thr[c] if c < q else np.float32(np.inf)
    n = 0
    stopped = stop
    listed = ids.shape[0] > 0
    for t in range(start, stop):
        if cap - n < q:
            stopped = t
            break
        i = ids[t] if listed else t
        wsum = _accumulate_row(tag, idx, w, table, i, acc, nbad)
        inv = np.float32(1.0) / wsum if wsum > 0 else np.float32(0.0)
        if q == 1:  # _nb_sum_q1 divides (sparse_weighted_sum's one-column kernel); x * 1 = x
            acc[0] = acc[0] / wsum if wsum > 0 else np.float32(0.0)
            inv = np.float32(1.0)
        hit = False
        for c0 in range(0, qp, _LANES):  # scale, count, test; most rows keep nothing (padding: 0 < inf)
            hit |= _scale_test_lanes(acc, c0, th, pos, inv)
        if hit:
            for c in range(q):
                if acc[c] >= th[c]:
                    rows_out[n] = i
                    cols_out[n] = c
                    vals_out[n] = acc[c]
                    n += 1
    for c in range(q):
        n_pos[c] += pos[c]
    return stopped, n, nbad[0]


_SELECT_REGISTER_VECTORS_MAX = 4
"""Widest table (8-lane vectors, Q <= 32) whose row sums :func:`_select_row` keeps in registers; wider
tables, and a one-column table, go through :func:`_nb_select`."""
SELECT_REGISTER_COLUMNS_MAX = _SELECT_REGISTER_VECTORS_MAX * _LANES
"""Columns up to which :func:`sparse_weighted_sum_select` keeps a row in registers (compiled per group of 8:
a server warms each width up)."""


@intrinsic
def _select_row(typingctx, tag, vtag, idx, w, table, i, th, pos, acc):
    """Row i of :func:`_nb_select` (Q >= 2) with the sums in registers: ``tag`` (0,) * S slots and ``vtag``
    (0,) * NV vectors of 8 columns (``table`` [K + 1, 8 NV] f32 from :func:`_select_table`, C-contiguous;
    its zero row K is not read here), both known at compile time, so the loops are unrolled. A slot that
    is dead, or names an id outside [0, K), leaves the sums by a select (the same bits whatever the table
    holds). Then, as :func:`_scale_test_lanes`: ``acc`` [8 NV] = sums x (1 / wsum, 0 without a live slot),
    ``pos`` [8 NV] int32 -= (acc > 0), and returns (any acc >= th, #live slots with a bad id) packed as
    ``2 * bad + hit``. The rows that :func:`_select_block` does not take (a ragged end, a nearly full
    buffer) come here: LLVM makes the weight-sum selects branches on each slot's liveness, and rows one at
    a time cost ~2.5x the block's."""
    n_slots, n_vec = tag.count, vtag.count
    if not (1 <= n_vec <= _SELECT_REGISTER_VECTORS_MAX and table.layout == "C" and idx.layout == "C"
            and w.layout == "C" and (not isinstance(w.dtype, types.Float) or w.dtype.bitwidth == 32)):
        return None
    sig = types.int64(tag, vtag, idx, w, table, i, th, pos, acc)

    def codegen(context, builder, signature, args):
        _, _, idx_v, w_v, tab_v, i_v, th_v, pos_v, acc_v = args
        ty = signature.args
        f8, i8x, i32, splat, const, lanes_ptr, _ = _lane_helpers(context, builder)
        i64, f32 = _ir.IntType(64), _ir.FloatType()
        ity, wty = ty[2].dtype, ty[3].dtype
        tab = context.make_array(ty[4])(context, builder, tab_v)
        k = builder.sub(builder.extract_value(tab.shape, 0), _ir.Constant(i64, 1))   # [K + 1, 8 NV]: K ids
        ip = context.make_array(ty[2])(context, builder, idx_v).data
        wp = context.make_array(ty[3])(context, builder, w_v).data
        zero32 = _ir.Constant(f32, 0.0)
        nbad = _ir.Constant(i64, 0)
        base = builder.mul(i_v, _ir.Constant(i64, n_slots))
        accs = [const(0.0)] * n_vec
        wsum = zero32
        for j in range(n_slots):
            at = builder.add(base, _ir.Constant(i64, j))
            e = builder.load(builder.gep(ip, [at]))
            e = builder.sext(e, i64) if ity.bitwidth < 64 else e
            wr = builder.load(builder.gep(wp, [at]))
            if isinstance(wty, types.Float):  # float32 (_numpy_views passes float16 as uint16 bits)
                wj = wr
            elif wty.bitwidth == 16:  # binary16 bits
                wj = builder.fpext(builder.bitcast(wr, _ir.HalfType()), f32)
            else:  # uint8 quantised weights: their integer value, as np.float32(x)
                wj = builder.uitofp(wr, f32)
            live = builder.fcmp_ordered(">", wj, zero32)
            inside = builder.icmp_unsigned("<", e, k)
            nbad = builder.add(nbad, builder.zext(builder.and_(live, builder.not_(inside)), i64))
            ok = builder.and_(live, inside)
            wsum = builder.select(ok, builder.fadd(wsum, wj), wsum)
            row = builder.mul(builder.select(inside, e, _ir.Constant(i64, 0)), _ir.Constant(i64, 8 * n_vec))
            ws = splat(wj)
            oks = splat(ok, _ir.VectorType(_ir.IntType(1), _LANES))
            for v in range(n_vec):
                t = builder.load(lanes_ptr(tab_v, ty[4], builder.add(row, _ir.Constant(i64, 8 * v))), align=4)
                accs[v] = builder.select(oks, builder.fadd(accs[v], builder.fmul(t, ws)), accs[v])
        has = builder.fcmp_ordered(">", wsum, zero32)
        inv = splat(builder.select(has, builder.fdiv(_ir.Constant(f32, 1.0), wsum), zero32))
        hit = _ir.Constant(_ir.IntType(1), 0)
        for v in range(n_vec):
            off = _ir.Constant(i64, 8 * v)
            val = builder.fmul(accs[v], inv)
            builder.store(val, lanes_ptr(acc_v, ty[8], off), align=4)
            p_ptr = builder.bitcast(lanes_ptr(pos_v, ty[7], off), i8x.as_pointer())
            positive = builder.sext(builder.fcmp_ordered(">", val, const(0.0)), i8x)
            builder.store(builder.sub(builder.load(p_ptr, align=4), positive), p_ptr, align=4)
            keep = builder.bitcast(builder.fcmp_ordered(">=", val, builder.load(lanes_ptr(th_v, ty[6], off), align=4)),
                                   _ir.IntType(_LANES))
            hit = builder.or_(hit, builder.icmp_unsigned("!=", keep, _ir.Constant(_ir.IntType(_LANES), 0)))
        return builder.add(builder.shl(nbad, _ir.Constant(i64, 1)), builder.zext(hit, i64))

    return sig, codegen


_SELECT_BLOCK = 8
"""Rows per step of :func:`_select_block` (one row per float32 lane for the weights, their sum and 1 / sum)."""


def _select_table(tt: np.ndarray) -> np.ndarray:
    """[K, Q] float32 -> [K + 1, QP] float32 C-contiguous for the register kernels: zero-padded to QP
    columns (:func:`_padded_table`) plus a zero row K. A dead slot, or one naming an id outside [0, K),
    reads row K with weight +0.0: it adds +0.0 x +0.0 = +0.0 to every sum, which changes no sum (a sum
    that starts at +0.0 is never -0.0), whatever the table holds elsewhere, so no select is needed."""
    k, q = tt.shape
    out = np.zeros((k + 1, -(-q // _LANES) * _LANES), dtype=np.float32)
    out[:k, :q] = tt
    return out


@intrinsic
def _select_block(typingctx, tag, vtag, idx, w, table, rows, t0, th, pos, vals, keep):
    """Rows t0 .. t0 + 7 of idx [M, S] / w [M, S] (C-contiguous; the caller guarantees t0 + 8 <= M), or
    with ``rows`` [R] int64 (not None) the rows rows[t0 .. t0 + 7], as :func:`_select_row` does each, 8
    rows per call. ``table`` is [K + 1, 8 NV] (:func:`_select_table`: zero row K, (K + 1) 8 NV < 2^31),
    ``tag`` (0,) * S and ``vtag`` (0,) * NV as there.

    First the 8 S slots together, in row order (one load of the ids and one of the weights; listed
    rows: one load per row, each padded with dead slots to a multiple of 8, no shuffles across rows):
    ``ok = w > 0 and 0 <= id < K``; the weight kept (``ok``: w, else +0.0) and the element offset of the
    table row read (``ok``: id, else K, times 8 NV) go to stack slots. The weight sums follow one row per
    lane (``(0 + w0) + w1 ...``, the scalar order), and ``1 / wsum`` (0 without a live slot) is one
    vdivps for the 8 rows. Then one row at a time, 8 columns per lane, every slot is added as
    ``acc + t x w`` (a dead or bad slot adds +0.0: no select, no branch, so the 8 rows' chains overlap)
    and scaled by the row's ``1 / wsum``, the bits of :func:`_select_row`. Out: ``vals`` [8 x 8 NV] f32
    the scaled sums; ``keep`` [8] int64 per row the bit mask of its columns >= ``th`` [8 NV] (ordered:
    NaN is never kept nor positive); ``pos`` [8 NV] int32 += the 8 rows' (sum > 0), one read-modify-write
    per block. Returns the bit mask of the rows with a kept column + 256 x #live slots with a bad id."""
    n_slots, n_vec = tag.count, vtag.count
    ok_w = isinstance(w.dtype, types.Float) and w.dtype.bitwidth == 32 or (
        isinstance(w.dtype, types.Integer) and not w.dtype.signed and w.dtype.bitwidth in (8, 16))
    if not (1 <= n_vec <= _SELECT_REGISTER_VECTORS_MAX and n_slots >= 1 and ok_w and table.layout == "C"
            and idx.layout == "C" and w.layout == "C" and isinstance(idx.dtype, types.Integer)
            and idx.dtype.signed and vals.layout == "C" and keep.layout == "C"
            and (rows is types.none or isinstance(rows, types.Array) and rows.dtype == types.int64)):
        return None
    gathered = rows is not types.none
    stride = -(-n_slots // _LANES) * _LANES if gathered else n_slots   # slots per row in the block's vectors
    sig = types.int64(tag, vtag, idx, w, table, rows, t0, th, pos, vals, keep)

    def codegen(context, builder, signature, args):
        _, _, idx_v, w_v, tab_v, rows_v, t0_v, th_v, pos_v, vals_v, keep_v = args
        ty = signature.args[:5] + signature.args[6:]   # as without ``rows``
        f8, i8x, i32, splat, const, lanes_ptr, _ = _lane_helpers(context, builder)
        i64, f32 = _ir.IntType(64), _ir.FloatType()
        ity, wty = ty[2].dtype, ty[3].dtype
        nrows = _SELECT_BLOCK
        ix = _ir.IntType(64 if ity.bitwidth == 64 else 32)          # id lane type
        ivec, mask_ty = _ir.VectorType(ix, nrows), _ir.VectorType(i32, nrows)
        tab = context.make_array(ty[4])(context, builder, tab_v)
        k = builder.sub(builder.extract_value(tab.shape, 0), _ir.Constant(i64, 1))   # the zero row
        ks = splat(builder.trunc(k, ix) if ix.width < 64 else k, ivec)
        base = builder.mul(t0_v, _ir.Constant(i64, n_slots))
        if gathered:  # row r = rows[t0 + r]: its n_slots elements, zero-padded to ``stride`` (a dead slot)
            ra = context.make_array(signature.args[5])(context, builder, rows_v)
            starts = [builder.mul(builder.load(builder.gep(ra.data, [builder.add(t0_v, _ir.Constant(i64, r))])),
                                  _ir.Constant(i64, n_slots)) for r in range(nrows)]
            # the next block's rows, while this one computes (listed rows are often far apart: cache misses)
            last = builder.sub(builder.extract_value(ra.shape, 0), _ir.Constant(i64, 1))
            i8p = _ir.IntType(8).as_pointer()
            pf = cgutils.get_or_insert_function(builder.module, _ir.FunctionType(_ir.VoidType(), [i8p, i32, i32, i32]),
                                                "llvm.prefetch.p0")
            ia, wa = (context.make_array(signature.args[n])(context, builder, v) for n, v in ((2, idx_v), (3, w_v)))
            for r in range(nrows):
                nx = builder.add(t0_v, _ir.Constant(i64, nrows + r))
                nx = builder.select(builder.icmp_signed("<", nx, last), nx, last)
                st = builder.mul(builder.load(builder.gep(ra.data, [nx])), _ir.Constant(i64, n_slots))
                for arr in (ia, wa):
                    builder.call(pf, [builder.bitcast(builder.gep(arr.data, [st]), i8p), _ir.Constant(i32, 0),
                                      _ir.Constant(i32, 3), _ir.Constant(i32, 1)])

        def block(arr_v, arr_ty, elt):  # the rows' elements in row order: one load, or one per row
            a = context.make_array(arr_ty)(context, builder, arr_v)
            if not gathered:
                ptr = builder.bitcast(builder.gep(a.data, [base]), _ir.VectorType(elt, nrows * n_slots).as_pointer())
                return builder.load(ptr, align=1)
            zeros = _ir.Constant(_ir.VectorType(elt, n_slots), [0 if isinstance(elt, _ir.IntType) else 0.0] * n_slots)
            widen = _ir.Constant(_ir.VectorType(i32, stride), list(range(n_slots)) + [n_slots] * (stride - n_slots))
            parts = []
            for st in starts:
                ptr = builder.bitcast(builder.gep(a.data, [st]), _ir.VectorType(elt, n_slots).as_pointer())
                v = builder.load(ptr, align=1)
                parts.append(builder.shuffle_vector(v, zeros, widen) if stride > n_slots else v)
            while len(parts) > 1:   # concatenate pairwise
                n = parts[0].type.count
                cat = _ir.Constant(_ir.VectorType(i32, 2 * n), list(range(2 * n)))
                parts = [builder.shuffle_vector(parts[i], parts[i + 1], cat) for i in range(0, len(parts), 2)]
            return parts[0]

        ids = block(idx_v, ty[2], _ir.IntType(ity.bitwidth))
        wts = block(w_v, ty[3], f32 if isinstance(wty, types.Float) else _ir.IntType(wty.bitwidth))
        zero = const(0.0)
        wsum = zero
        spill_e = cgutils.alloca_once(builder, _ir.ArrayType(ix, nrows * stride))    # [8][stride] rows read
        spill_w = cgutils.alloca_once(builder, _ir.ArrayType(f32, nrows * stride))   # [8][stride] weights kept
        spill_inv = cgutils.alloca_once(builder, _ir.ArrayType(f32, nrows))         # [8] 1 / wsum

        def at(arr, n):
            return builder.gep(arr, [_ir.Constant(i32, 0), _ir.Constant(i32, n)])

        # the 8 rows' slots elementwise, in row order
        n_el = nrows * stride
        e = builder.sext(ids, _ir.VectorType(ix, n_el)) if ity.bitwidth < ix.width else ids
        if isinstance(wty, types.Float):
            wj = wts
        elif wty.bitwidth == 16:  # binary16 bits
            wj = builder.fpext(builder.bitcast(wts, _ir.VectorType(_ir.HalfType(), n_el)), _ir.VectorType(f32, n_el))
        else:  # uint8 quantised weights: their integer value
            wj = builder.uitofp(wts, _ir.VectorType(f32, n_el))
        zeros = _ir.Constant(_ir.VectorType(f32, n_el), [0.0] * n_el)
        kn = builder.shuffle_vector(ks, ks, _ir.Constant(_ir.VectorType(i32, n_el), [0] * n_el))
        live = builder.fcmp_ordered(">", wj, zeros)
        inside = builder.icmp_unsigned("<", e, kn)
        ok = builder.and_(live, inside)
        bad = builder.bitcast(builder.and_(live, builder.not_(inside)), _ir.IntType(n_el))
        nbad = builder.ctpop(bad)   # i(8 S)
        nbad = builder.zext(nbad, i64) if n_el < 64 else builder.trunc(nbad, i64) if n_el > 64 else nbad
        wl = builder.select(ok, wj, zeros)
        offs = builder.mul(builder.select(ok, e, kn), _ir.Constant(_ir.VectorType(ix, n_el), [8 * n_vec] * n_el))
        builder.store(offs, builder.bitcast(spill_e, _ir.VectorType(ix, n_el).as_pointer()), align=4)  # offsets
        builder.store(wl, builder.bitcast(spill_w, _ir.VectorType(f32, n_el).as_pointer()), align=4)
        for j in range(n_slots):  # the weight sums one row per lane, in slot order
            pick = _ir.Constant(mask_ty, [r * stride + j for r in range(nrows)])
            wsum = builder.fadd(wsum, builder.shuffle_vector(wl, _ir.Constant(wl.type, _ir.Undefined), pick))
        inv = builder.select(builder.fcmp_ordered(">", wsum, zero), builder.fdiv(const(1.0), wsum), zero)
        builder.store(inv, builder.bitcast(spill_inv, f8.as_pointer()), align=4)
        # read back as scalars (an empty asm taking the addresses keeps LLVM from lane extracts, as _q1_block)
        ptrs = [spill_e, spill_w, spill_inv]
        builder.asm(_ir.FunctionType(_ir.VoidType(), [p.type for p in ptrs]), "", "r,r,r,~{memory}", ptrs, True)
        ths = [builder.load(lanes_ptr(th_v, ty[6], _ir.Constant(i64, 8 * v)), align=4) for v in range(n_vec)]
        counts = [_ir.Constant(i8x, [0] * _LANES)] * n_vec
        hits = _ir.Constant(i64, 0)
        keep_a = context.make_array(ty[9])(context, builder, keep_v)
        for r in range(nrows):
            accs = [zero] * n_vec
            for j in range(n_slots):
                row = builder.load(at(spill_e, stride * r + j))
                row = builder.zext(row, i64) if ix.width < 64 else row
                ws = splat(builder.load(at(spill_w, stride * r + j)))
                for v in range(n_vec):
                    t = builder.load(lanes_ptr(tab_v, ty[4], builder.add(row, _ir.Constant(i64, 8 * v))), align=4)
                    accs[v] = builder.fadd(accs[v], builder.fmul(t, ws))
            scale = splat(builder.load(at(spill_inv, r)))
            m = _ir.Constant(i64, 0)
            for v in range(n_vec):
                val = builder.fmul(accs[v], scale)
                builder.store(val, lanes_ptr(vals_v, ty[8], _ir.Constant(i64, 8 * (r * n_vec + v))), align=4)
                counts[v] = builder.sub(counts[v], builder.sext(builder.fcmp_ordered(">", val, zero), i8x))
                kb = builder.bitcast(builder.fcmp_ordered(">=", val, ths[v]), _ir.IntType(_LANES))
                m = builder.or_(m, builder.shl(builder.zext(kb, i64), _ir.Constant(i64, 8 * v)))
            builder.store(m, builder.gep(keep_a.data, [_ir.Constant(i64, r)]))
            hit = builder.zext(builder.icmp_unsigned("!=", m, _ir.Constant(i64, 0)), i64)
            hits = builder.or_(hits, builder.shl(hit, _ir.Constant(i64, r)))
        for v in range(n_vec):
            p_ptr = builder.bitcast(lanes_ptr(pos_v, ty[7], _ir.Constant(i64, 8 * v)), i8x.as_pointer())
            builder.store(builder.add(builder.load(p_ptr, align=4), counts[v]), p_ptr, align=4)
        return builder.add(hits, builder.shl(nbad, _ir.Constant(i64, 8)))

    return sig, codegen


@njit(fastmath=False, cache=True, nogil=True)
def _nb_select_regs(tag, vtag, idx, w, table, q, thr, ids, start, stop, rows_out, cols_out, vals_out,
                    n_pos):  # pragma: no cover - compiled
    """:func:`_nb_select` for Q >= 2 with the rows in registers, ``table`` [K + 1, QP] from
    :func:`_select_table`: the same entries, bits and counts, the same stop rule and return value.
    Blocks of 8 rows go through :func:`_select_block` while the buffer has room for 8 full rows (8 listed
    rows that are not consecutive are first copied into an 8-row scratch; ``ids`` ascend, distinct, as
    the caller checks); the rest, one row at a time through :func:`_select_row`."""
    k, qp = table.shape
    cap = rows_out.shape[0]
    nb = _SELECT_BLOCK
    acc = np.empty(qp, dtype=np.float32)
    vals = np.empty(nb * qp, dtype=np.float32)
    keep = np.zeros(nb, dtype=np.int64)
    nbad = 0
    th = np.empty(qp, dtype=np.float32)  # padded to QP lanes
    pos = np.zeros(qp, dtype=np.int32)
    for c in range(qp):
        th[c] = thr[c] if c < q else np.float32(np.inf)
    cols = (np.int64(1) << q) - 1
    n = 0
    listed = ids.shape[0] > 0
    t = start
    while t + nb <= stop and cap - n >= nb * q:   # every row of the block passes the per-row stop test
        # (a call site per case: choosing the arrays by a conditional costs reference counting per block)
        if not listed:
            res = _select_block(tag, vtag, idx, w, table, None, np.int64(t), th, pos, vals, keep)
        elif ids[t + nb - 1] - ids[t] == nb - 1:   # 8 consecutive rows (the ids ascend, distinct)
            res = _select_block(tag, vtag, idx, w, table, None, np.int64(ids[t]), th, pos, vals, keep)
        else:
            res = _select_block(tag, vtag, idx, w, table, ids, np.int64(t), th, pos, vals, keep)
        nbad += res >> 8
        hit = res & 255
        while hit != 0:   # the rows with a kept column, then their columns, by their bits
            r = trailing_zeros(hit)
            hit &= hit - 1
            i = ids[t + r] if listed else t + r
            m = keep[r] & cols
            while m != 0:
                c = trailing_zeros(m)
                rows_out[n] = i
                cols_out[n] = c
                vals_out[n] = vals[r * qp + c]
                n += 1
                m &= m - 1
        t += nb
    stopped = stop
    while t < stop:
        if cap - n < q:
            stopped = t
            break
        i = ids[t] if listed else t
        r = _select_row(tag, vtag, idx, w, table, np.int64(i), th, pos, acc)
        nbad += r >> 1
        if r & 1:
            for c in range(q):
                if acc[c] >= th[c]:
                    rows_out[n] = i
                    cols_out[n] = c
                    vals_out[n] = acc[c]
                    n += 1
        t += 1
    for c in range(q):
        n_pos[c] += pos[c]
    return stopped, n, nbad


# --------------------------------------------------------------------------------------------
# float16 codebook x float32 queries (eq. 7 without a [K, D] float32 copy)
# --------------------------------------------------------------------------------------------

_HALF_BLOCK = 32
"""Codebook rows per work item of :func:`_nb_half_matmul_t` (decoded once into a float32 scratch)."""


@njit(parallel=True, fastmath=True, cache=True, nogil=True)
def _nb_half_matmul_t(cb_bits, t, out):  # pragma: no cover - compiled
    """cb_bits [K, D] uint16 (binary16 bits), t [QP, D] f32 (QP a multiple of 4, zero padded)
    -> out [K, QP] f32 = C @ t^T in float32 sums.

    Every column goes through the same 4-column loop (hence the padding), so a column's values do
    not depend on the batch it came in."""
    k, d = cb_bits.shape
    qp = t.shape[0]
    for b in prange((k + _HALF_BLOCK - 1) // _HALF_BLOCK):
        r0 = b * _HALF_BLOCK
        r1 = min(k, r0 + _HALF_BLOCK)
        rows = np.empty((r1 - r0, d), dtype=np.float32)
        for r in range(r0, r1):
            for c in range(d):
                rows[r - r0, c] = _weight(cb_bits[r, c])
        for j in range(0, qp, 4):
            for r in range(r0, r1):
                a0 = np.float32(0.0)
                a1 = np.float32(0.0)
                a2 = np.float32(0.0)
                a3 = np.float32(0.0)
                for c in range(d):
                    x = rows[r - r0, c]
                    a0 += x * t[j, c]
                    a1 += x * t[j + 1, c]
                    a2 += x * t[j + 2, c]
                    a3 += x * t[j + 3, c]
                out[r, j] = a0
                out[r, j + 1] = a1
                out[r, j + 2] = a2
                out[r, j + 3] = a3


def half_matmul_t(codebook: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    """``codebook`` [K, D] float16 CPU @ ``text`` [Q, D] float32 CPU ^T -> [K, Q] float32.

    What ``codebook.float() @ text.T`` gives (float32 sums; the order of the D-long sums differs),
    without the per-call [K, D] float32 copy of the codebook (26.7 MB at K = 8.7K, D = 768)."""
    if codebook.dtype != torch.float16 or codebook.ndim != 2 or codebook.device.type != "cpu":
        raise SparseFieldError("codebook", f"got {codebook.dtype} {tuple(codebook.shape)} on {codebook.device}, "
                                           "expected a [K, D] float16 CPU tensor")
    if text.ndim != 2 or text.shape[1] != codebook.shape[1] or text.device.type != "cpu":
        raise SparseFieldError("text", f"got {tuple(text.shape)} on {text.device}, expected [Q, {codebook.shape[1]}] on CPU")
    k, q = int(codebook.shape[0]), int(text.shape[0])
    qp = -(-q // 4) * 4
    if k == 0 or q == 0 or codebook.shape[1] == 0:
        return torch.zeros((k, q), dtype=torch.float32)
    padded = np.zeros((qp, codebook.shape[1]), dtype=np.float32)  # [QP, D]: every column in a 4-group
    padded[:q] = text.float().numpy()
    out = np.empty((k, qp), dtype=np.float32)
    _nb_half_matmul_t(np.ascontiguousarray(codebook.numpy()).view(np.uint16), padded, out)
    return torch.from_numpy(out[:, :q] if qp == q else np.ascontiguousarray(out[:, :q]))


@njit(parallel=True, fastmath=False, cache=True, nogil=True)
def _nb_row_softmax(x, q, temperature, out):  # pragma: no cover - compiled
    """x [K, QP] f32 (first q columns used) -> out [K, q] f32 = softmax(temperature * x) per row
    (max subtracted, float32 exps, sums left to right)."""
    for r in prange(x.shape[0]):
        top = np.float32(-np.inf)
        for c in range(q):
            top = max(top, temperature * x[r, c])
        total = np.float32(0.0)
        for c in range(q):
            e = np.exp(temperature * x[r, c] - top)
            out[r, c] = e
            total += e
        for c in range(q):
            out[r, c] = out[r, c] / total


def entry_softmax(codebook: torch.Tensor, text: torch.Tensor, temperature: float) -> torch.Tensor:
    """``softmax(temperature * codebook @ text^T)`` per row: [K, D] float16 / float32 CPU codebook,
    [Q, D] float32 CPU unit texts -> [K, Q] float32 (the table of eq. 8 classification).

    One parallel pass for the cosines (the 4-column loop of :func:`half_matmul_t`, reading a float32
    codebook as it is) and one for the softmax. For K = 8.7K, D = 768, Q = 20 on 2 cores this took
    ~8 ms of CPU where torch's matmul + softmax took ~40 (docs/performance.md)."""
    if codebook.dtype not in (torch.float16, torch.float32) or codebook.ndim != 2 or codebook.device.type != "cpu":
        raise SparseFieldError("codebook", f"got {codebook.dtype} {tuple(codebook.shape)} on {codebook.device}, "
                                           "expected a [K, D] float16 or float32 CPU tensor")
    if text.ndim != 2 or text.shape[1] != codebook.shape[1] or text.device.type != "cpu":
        raise SparseFieldError("text", f"got {tuple(text.shape)} on {text.device}, "
                                       f"expected [Q, {codebook.shape[1]}] on CPU")
    k, q = int(codebook.shape[0]), int(text.shape[0])
    if k == 0 or q == 0:
        return torch.zeros((k, q), dtype=torch.float32)
    qp = -(-q // 4) * 4
    padded = np.zeros((qp, codebook.shape[1]), dtype=np.float32)
    padded[:q] = text.float().numpy()
    cb = np.ascontiguousarray(codebook.numpy())
    logits = np.empty((k, qp), dtype=np.float32)
    _nb_half_matmul_t(cb.view(np.uint16) if codebook.dtype == torch.float16 else cb, padded, logits)
    out = np.empty((k, q), dtype=np.float32)
    _nb_row_softmax(logits, q, np.float32(temperature), out)
    return torch.from_numpy(out)


# --------------------------------------------------------------------------------------------
# codebook x float32 queries (eq. 7 for up to 64 texts, rows on plain threads)
# --------------------------------------------------------------------------------------------

_COS_ROWS = 4
"""Codebook rows per :func:`_cos_block` call (their 4 x NV accumulators stay in registers)."""
_COS_MIN_ROWS = 2048
"""Codebook rows per thread at least in :func:`entry_cosines` (a row costs ~0.3-1 us, not ~10 ns)."""
_COS_BLOCK = 32
"""Feature dimensions per partial sum of :func:`_cos_block`."""
COSINE_MAX_QUERIES = 8 * _ROW_VECTORS_MAX
"""Largest Q of :func:`entry_cosines` (64)."""


@intrinsic
def _cos_block(typingctx, vtag, rtag, cb, tt, r, out):
    """out[r + i, :] = cb[r + i] @ tt for the R = len(rtag) rows i (cb [K, D] f32 or u16 binary16
    bits, tt [D, 8 NV] f32, out [K, 8 NV] f32, all C-contiguous; NV = len(vtag)): float32 sums by ``llvm.fmuladd`` (fused
    where the CPU has FMA), in order within blocks of :data:`_COS_BLOCK` d, the block sums added in
    order (a sequential sum over D = 768 had ~3x torch's rounding error); the R x NV <8 x float>
    block sums in registers."""
    n_vec, n_rows = vtag.count, rtag.count
    if not (cb.layout == tt.layout == out.layout == "C" and tt.dtype == out.dtype == types.float32
            and cb.dtype in (types.float32, types.uint16)):
        return None
    sig = types.void(vtag, rtag, cb, tt, r, out)

    def codegen(context, builder, signature, args):
        _, _, cb_v, tt_v, r_v, out_v = args
        ty = signature.args
        f8, i8x, i32, splat, const, lanes_ptr, real_lanes = _lane_helpers(context, builder)
        i64 = _ir.IntType(64)
        cba = context.make_array(ty[2])(context, builder, cb_v)
        d = builder.extract_value(cba.shape, 1)
        fma = cgutils.get_or_insert_function(builder.module, _ir.FunctionType(f8, [f8, f8, f8]),
                                             f"llvm.fmuladd.v{_LANES}f32")
        accs = [[cgutils.alloca_once(builder, f8) for _ in range(n_vec)] for _ in range(n_rows)]
        part = [[cgutils.alloca_once(builder, f8) for _ in range(n_vec)] for _ in range(n_rows)]
        for row in accs:
            for a in row:
                builder.store(const(0.0), a)
        qp = _ir.Constant(i64, 8 * n_vec)
        blk = _ir.Constant(i64, _COS_BLOCK)
        n_blk = builder.udiv(builder.add(d, _ir.Constant(i64, _COS_BLOCK - 1)), blk)
        with cgutils.for_range(builder, n_blk) as outer:
            c0 = builder.mul(outer.index, blk)
            c1 = builder.select(builder.icmp_unsigned("<", builder.add(c0, blk), d), builder.add(c0, blk), d)
            for row in part:
                for a in row:
                    builder.store(const(0.0), a)
            with cgutils.for_range(builder, builder.sub(c1, c0)) as loop:
                c = builder.add(c0, loop.index)
                tv = [builder.load(lanes_ptr(tt_v, ty[3], builder.add(builder.mul(c, qp), _ir.Constant(i64, 8 * v))),
                                   align=4) for v in range(n_vec)]
                for i in range(n_rows):
                    at = builder.add(builder.mul(builder.add(r_v, _ir.Constant(i64, i)), d), c)
                    x = builder.load(builder.gep(cba.data, [at]))
                    if ty[2].dtype == types.uint16:  # binary16 bits
                        x = builder.fpext(builder.bitcast(x, _ir.HalfType()), _ir.FloatType())
                    x = splat(x)
                    for v in range(n_vec):
                        builder.store(builder.call(fma, [x, tv[v], builder.load(part[i][v])]), part[i][v])
            for i in range(n_rows):
                for v in range(n_vec):
                    builder.store(builder.fadd(builder.load(accs[i][v]), builder.load(part[i][v])), accs[i][v])
        for i in range(n_rows):
            for v in range(n_vec):
                at = builder.add(builder.mul(builder.add(r_v, _ir.Constant(i64, i)), qp), _ir.Constant(i64, 8 * v))
                builder.store(builder.load(accs[i][v]), lanes_ptr(out_v, ty[5], at), align=4)
        return context.get_dummy_value()

    return sig, codegen


@njit(fastmath=False, cache=True, nogil=True)
def _nb_cos_rows(vtag, cb, tt, r0, r1, out):  # pragma: no cover - compiled
    """Rows r0..r1 of out [K, 8 NV] = cb [K, D] @ tt [D, 8 NV] (:func:`_cos_block`, 4 rows a call)."""
    r = r0
    while r + _COS_ROWS <= r1:
        _cos_block(vtag, (0, 0, 0, 0), cb, tt, np.int64(r), out)
        r += _COS_ROWS
    for r in range(r, r1):
        _cos_block(vtag, (0,), cb, tt, np.int64(r), out)
    return 0


@njit(fastmath=True, cache=True, nogil=True)
def _nb_dot_rows(cb, t, r0, r1, out):  # pragma: no cover - compiled
    """Rows r0..r1 of out [K] = cb [K, D] f32 @ t [D] f32, each dot product vectorised along D
    (fastmath: LLVM's partial sums)."""
    for r in range(r0, r1):
        acc = np.float32(0.0)
        for c in range(cb.shape[1]):
            acc += cb[r, c] * t[c]
        out[r] = acc
    return 0


def entry_cosines(codebook: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    """``codebook`` [K, D] float32 or float16 CPU @ ``text`` [Q, D] float32 CPU ^T -> [K, Q] float32,
    for 1 <= Q <= :data:`COSINE_MAX_QUERIES` (eq. 7's table; ``semantics.entry_similarity``).

    Serial loops over codebook rows on :func:`_run_rows`'s threads: float32 sums in blocks of
    :data:`_COS_BLOCK` dimensions (fused multiply-adds where the CPU has FMA; not torch's blocking,
    so the last bits differ from ``codebook.float() @ text.T``), a float16 codebook decoded in
    registers (no [K, D] float32 copy). For Q >= 2 every column is computed alone in its lane, so
    its values do not depend on the batch it came in; a lone text (Q = 1) on a float32 codebook is
    one dot product per row along D (:func:`_nb_dot_rows`: other partial sums, so other last bits
    than in a batch, as with ``torch.mv``; the search scores a lone query as a batch of two). On the 2-core AMD box,
    K = 8.7K, D = 768, Q = 20: MKL's two OpenMP threads took ~24 ms of CPU, this 7
    (docs/performance.md)."""
    k, q = int(codebook.shape[0]), int(text.shape[0])
    if codebook.dtype not in (torch.float32, torch.float16) or codebook.ndim != 2 or codebook.device.type != "cpu":
        raise SparseFieldError("codebook", f"got {codebook.dtype} {tuple(codebook.shape)} on {codebook.device}, "
                                           "expected a [K, D] float32 or float16 CPU tensor")
    if (text.ndim != 2 or text.shape[1] != codebook.shape[1] or text.device.type != "cpu"
            or not 1 <= q <= COSINE_MAX_QUERIES):
        raise SparseFieldError("text", f"got {tuple(text.shape)} on {text.device}, "
                                       f"expected [Q, {codebook.shape[1]}] on CPU with 1 <= Q <= {COSINE_MAX_QUERIES}")
    cb = np.ascontiguousarray(codebook.numpy())
    cb = cb.view(np.uint16) if codebook.dtype == torch.float16 else cb
    if q == 1 and codebook.dtype == torch.float32:  # a dot product per row (the lanes would be 7/8 padding;
        # float16: the per-element decode kept LLVM from vectorising it, 2x slower than the lanes)
        col = np.empty(k, dtype=np.float32)
        if k:
            _run_rows(_nb_dot_rows, k, (cb, np.ascontiguousarray(text.float().numpy()[0])), (col,), _COS_MIN_ROWS)
        return torch.from_numpy(col)[:, None]
    n_vec = -(-q // _LANES)
    tt = np.zeros((codebook.shape[1], n_vec * _LANES), dtype=np.float32)  # [D, QP]
    tt[:, :q] = text.float().numpy().T
    out = np.empty((k, n_vec * _LANES), dtype=np.float32)
    if k:
        _run_rows(_nb_cos_rows, k, (_slot_tag(n_vec), cb, tt), (out,), _COS_MIN_ROWS)
    return torch.from_numpy(out[:, :q] if n_vec * _LANES == q else np.ascontiguousarray(out[:, :q]))
