"""Sparse-field kernels (embodiedsplat.kernels) against a float64 per-row reference, both back ends."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from embodiedsplat import kernels
from embodiedsplat.kernels import SparseFieldError, sparse_weighted_argmax, sparse_weighted_sum

BACKENDS = kernels.available_backends()


def reference(idx: np.ndarray, w: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Plain per-row float64 evaluation of the contract: [M, Q] float64 (rows without live slot: 0)."""
    m, s = idx.shape
    out = np.zeros((m, table.shape[1]), dtype=np.float64)
    t64 = table.astype(np.float64)
    for i in range(m):
        total = 0.0
        for j in range(s):
            wij = float(w[i, j])
            if wij > 0:
                total += wij
                out[i] += wij * t64[idx[i, j]]
        if total > 0:
            out[i] /= total
    return out


def random_field(rng, m, s, k, q, dead=0.3, half=False, int64=False):
    """Random caches: ids in [0, K) for live slots, garbage ids (-1, K + 7) in some dead slots."""
    idx = rng.integers(0, k, size=(m, s))
    w = rng.random((m, s)).astype(np.float32) + 1e-3
    kill = rng.random((m, s)) < dead
    w[kill] = 0.0
    w[kill & (rng.random((m, s)) < 0.5)] = -1.0  # negative weights are dead too
    garbage = kill & (rng.random((m, s)) < 0.5)
    idx[garbage] = np.where(rng.random(int(garbage.sum())) < 0.5, -1, k + 7)
    if m > 3:
        w[:3] = 0.0  # some all-dead rows
    table = rng.standard_normal((k, q)).astype(np.float32)
    w_t = torch.from_numpy(w)
    if half:
        w_t = w_t.half()
    idx_t = torch.from_numpy(idx.astype(np.int64 if int64 else np.int32))
    return idx_t, w_t, torch.from_numpy(table)


def as_ref(idx, w, table):
    return reference(idx.numpy(), w.float().numpy(), table.double().numpy())


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("q", [1, 3, 20])
@pytest.mark.parametrize("half", [False, True])
def test_sum_matches_reference(backend, q, half):
    rng = np.random.default_rng(q + 10 * half)
    idx, w, table = random_field(rng, 3000, 5, 97, q, half=half)
    got = sparse_weighted_sum(idx, w, table, backend=backend)
    assert got.dtype == torch.float32 and got.shape == (3000, q)
    ref = as_ref(idx, w, table)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-5, atol=1e-5)
    assert np.all(got[:3].numpy() == 0.0)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("q", [1, 2, 20, 33])
@pytest.mark.parametrize("half", [False, True])
def test_argmax_matches_reference(backend, q, half):
    rng = np.random.default_rng(100 + q + half)
    idx, w, table = random_field(rng, 3000, 5, 61, q, half=half)
    labels, values = sparse_weighted_argmax(idx, w, table, backend=backend)
    assert labels.dtype == torch.int64 and values.dtype == torch.float32
    ref = as_ref(idx, w, table)
    live = (w.float() > 0).any(1).numpy()
    assert np.all(labels.numpy()[~live] == -1) and np.all(values.numpy()[~live] == 0)
    np.testing.assert_allclose(values.numpy()[live], ref[live].max(1), rtol=1e-5, atol=1e-5)
    # the chosen label attains the maximum (ties and float32 rounding may pick another argmax)
    chosen = ref[live, labels.numpy()[live]]
    np.testing.assert_allclose(chosen, ref[live].max(1), rtol=1e-5, atol=1e-5)
    assert (labels.numpy()[live] == ref[live].argmax(1)).mean() > 0.99


@pytest.mark.parametrize("backend", BACKENDS)
def test_int64_ids_and_out_argument(backend):
    rng = np.random.default_rng(7)
    idx, w, table = random_field(rng, 500, 5, 40, 4, int64=True)
    ref = as_ref(idx, w, table)
    out = torch.full((500, 4), float("nan"))
    res = sparse_weighted_sum(idx, w, table, out=out, backend=backend)
    assert res is out
    np.testing.assert_allclose(out.numpy(), ref, rtol=1e-5, atol=1e-5)
    # a non-contiguous `out` (column slice of a wider buffer) is filled too
    wide = torch.full((500, 8), -5.0)
    res = sparse_weighted_sum(idx, w, table, out=wide[:, 2:6], backend=backend)
    np.testing.assert_allclose(wide[:, 2:6].numpy(), ref, rtol=1e-5, atol=1e-5)
    assert torch.all(wide[:, :2] == -5.0) and torch.all(wide[:, 6:] == -5.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_non_contiguous_inputs(backend):
    rng = np.random.default_rng(11)
    idx, w, table = random_field(rng, 800, 10, 50, 6)
    idx_nc, w_nc = idx[::2, ::2], w[::2, ::2]  # strided views [400, 5]
    table_nc = torch.from_numpy(np.asfortranarray(table.numpy()))  # column-major [K, Q]
    assert not idx_nc.is_contiguous() and not table_nc.is_contiguous()
    ref = as_ref(idx_nc.contiguous(), w_nc.contiguous(), table)
    got = sparse_weighted_sum(idx_nc, w_nc, table_nc, backend=backend)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-5, atol=1e-5)
    labels, values = sparse_weighted_argmax(idx_nc, w_nc, table_nc.t().contiguous().t(), backend=backend)
    live = ref.any(1) | (w_nc > 0).any(1).numpy()
    np.testing.assert_allclose(values.numpy()[live], ref[live].max(1), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_float16_weights_decode_exactly(backend):
    # every positive finite binary16 value (normals and subnormals) as a weight, one slot per row:
    # the renormalised sum must return the table entry exactly, and the dead encodings give 0
    bits = np.arange(0, 1 << 16, dtype=np.uint16)
    w16 = torch.from_numpy(bits.view(np.float16).copy()).reshape(-1, 1)  # [65536, 1]
    idx = torch.zeros((65536, 1), dtype=torch.int32)
    table = torch.tensor([[0.75]])
    got = sparse_weighted_sum(idx, w16, table, backend=backend).numpy()[:, 0]
    wf = w16.float().numpy()[:, 0]
    live = wf > 0  # +0, negatives and NaNs are dead; +inf is live but inf/inf = nan
    finite = live & np.isfinite(wf)
    assert np.all(got[finite] == np.float32(0.75))
    assert np.all(got[~live] == 0.0)
    # two slots: ratio of decoded halves must equal the float32 arithmetic on decoded values
    rng = np.random.default_rng(3)
    w2 = torch.from_numpy(rng.random((4096, 2)).astype(np.float16))
    w2[:100, 1] = torch.from_numpy(np.array([2.0**-20], np.float16))  # subnormal weights
    idx2 = torch.tensor([[0, 1]], dtype=torch.int32).expand(4096, 2).contiguous()
    table2 = torch.tensor([[1.0], [0.0]])
    got2 = sparse_weighted_sum(idx2, w2, table2, backend=backend).numpy()[:, 0]
    w2f = w2.double().numpy()
    np.testing.assert_allclose(got2, w2f[:, 0] / w2f.sum(1), rtol=2e-7, atol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_all_dead_and_empty(backend):
    idx = torch.full((5, 5), -1, dtype=torch.int32)
    w = torch.zeros((5, 5))
    table = torch.ones((3, 4))
    assert torch.all(sparse_weighted_sum(idx, w, table, backend=backend) == 0)
    labels, values = sparse_weighted_argmax(idx, w, table, backend=backend)
    assert torch.all(labels == -1) and torch.all(values == 0)
    empty_i, empty_w = torch.zeros((0, 5), dtype=torch.int32), torch.zeros((0, 5))
    assert sparse_weighted_sum(empty_i, empty_w, table, backend=backend).shape == (0, 4)
    labels, values = sparse_weighted_argmax(empty_i, empty_w, table, backend=backend)
    assert labels.shape == (0,) and values.shape == (0,)
    # an empty codebook is fine while no slot is live
    assert torch.all(sparse_weighted_sum(idx, w, torch.zeros((0, 2)), backend=backend) == 0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_errors(backend):
    idx = torch.zeros((4, 5), dtype=torch.int32)
    w = torch.ones((4, 5))
    table = torch.ones((3, 2))
    bad = idx.clone()
    bad[2, 1] = 3  # live slot with id == K
    with pytest.raises(SparseFieldError, match="outside") as err:
        sparse_weighted_sum(bad, w, table, backend=backend)
    assert err.value.field == "idx"
    bad[2, 1] = -2
    with pytest.raises(SparseFieldError, match="outside"):
        sparse_weighted_argmax(bad, w, table, backend=backend)
    with pytest.raises(SparseFieldError, match="idx"):
        sparse_weighted_sum(idx.float(), w, table, backend=backend)
    with pytest.raises(SparseFieldError, match="w"):
        sparse_weighted_sum(idx, w[:, :4], table, backend=backend)
    with pytest.raises(SparseFieldError, match="table"):
        sparse_weighted_sum(idx, w, table[0], backend=backend)
    with pytest.raises(SparseFieldError, match="out"):
        sparse_weighted_sum(idx, w, table, out=torch.empty((4, 3)), backend=backend)
    with pytest.raises(SparseFieldError, match="table"):
        sparse_weighted_argmax(idx, w, torch.ones((3, 0)), backend=backend)
    with pytest.raises(SparseFieldError, match="backend"):
        sparse_weighted_sum(idx, w, table, backend="cuda-magic")


def test_zero_copy_views_of_torch_tensors():
    idx = torch.zeros((10, 5), dtype=torch.int32)
    w = torch.ones((10, 5), dtype=torch.float16)
    ii, ww, _ = kernels._numpy_views(idx, w, torch.ones((1, 1)))
    assert ii.ctypes.data == idx.data_ptr() and ww.ctypes.data == w.data_ptr()
    assert ww.dtype == np.uint16


def test_backends_agree_at_scale():
    rng = np.random.default_rng(5)
    idx, w, table = random_field(rng, 200_000, 5, 8700, 20, half=True)
    a = sparse_weighted_sum(idx, w, table[:, :1], backend="numba")
    b = sparse_weighted_sum(idx, w, table[:, :1], backend="torch")
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    la, va = sparse_weighted_argmax(idx, w, table, backend="numba")
    lb, vb = sparse_weighted_argmax(idx, w, table, backend="torch")
    torch.testing.assert_close(va, vb, rtol=1e-5, atol=1e-6)
    assert (la == lb).float().mean() > 0.999


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    m=st.integers(0, 40),
    s=st.integers(1, 6),
    k=st.integers(1, 30),
    q=st.sampled_from([1, 2, 7, 8, 9, 20]),
    dead=st.floats(0.0, 1.0),
    half=st.booleans(),
)
def test_property_against_reference(seed, m, s, k, q, dead, half):
    rng = np.random.default_rng(seed)
    idx, w, table = random_field(rng, m, s, k, q, dead=dead, half=half)
    ref = as_ref(idx, w, table)
    live = (w.float() > 0).any(1).numpy()
    for backend in BACKENDS:
        got = sparse_weighted_sum(idx, w, table, backend=backend)
        np.testing.assert_allclose(got.numpy(), ref, rtol=1e-5, atol=1e-5)
        labels, values = sparse_weighted_argmax(idx, w, table, backend=backend)
        assert np.all(labels.numpy()[~live] == -1)
        if live.any():
            np.testing.assert_allclose(values.numpy()[live], ref[live].max(1), rtol=1e-5, atol=1e-5)
            chosen = ref[live, labels.numpy()[live]]
            np.testing.assert_allclose(chosen, ref[live].max(1), rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device: the torch path is tested on CPU above")
def test_cuda_uses_torch_path_and_matches_reference():
    rng = np.random.default_rng(9)
    idx, w, table = random_field(rng, 5000, 5, 300, 20, half=True)
    ref = as_ref(idx, w, table)
    got = sparse_weighted_sum(idx.cuda(), w.cuda(), table.cuda())
    assert got.device.type == "cuda"
    np.testing.assert_allclose(got.cpu().numpy(), ref, rtol=1e-5, atol=1e-5)
    labels, values = sparse_weighted_argmax(idx.cuda(), w.cuda(), table.cuda())
    live = (w.float() > 0).any(1).numpy()
    np.testing.assert_allclose(values.cpu().numpy()[live], ref[live].max(1), rtol=1e-5, atol=1e-5)
    assert np.all(labels.cpu().numpy()[~live] == -1)


def test_concurrent_calls_from_threads():
    # the service calls queries from a thread pool; the kernels release the GIL (nogil=True)
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(21)
    fields = [random_field(rng, 20_000, 5, 100, q, half=bool(q % 2)) for q in (1, 3, 20, 1)]
    refs = [sparse_weighted_sum(*f) for f in fields]
    with ThreadPoolExecutor(4) as pool:
        for _ in range(3):
            got = list(pool.map(lambda f: sparse_weighted_sum(*f), fields))
            for a, b in zip(got, refs, strict=True):
                assert torch.equal(a, b)


def test_arithmetic_half_decode_matches_numpy():
    # the decode used where the CPU has no hardware half conversion, checked on all 65536 encodings
    from numba import njit

    decode = kernels._half_bits_arith

    @njit
    def decode_all(bits, out):
        for i in range(bits.shape[0]):
            out[i] = decode(bits[i])

    bits = np.arange(1 << 16, dtype=np.uint16)
    out = np.empty(1 << 16, dtype=np.float32)
    decode_all(bits, out)
    expected = bits.view(np.float16).astype(np.float32)
    np.testing.assert_array_equal(out, expected)  # NaNs compare equal in assert_array_equal


def _select_reference(full: torch.Tensor, thr: torch.Tensor, start: int, stop: int):
    """Entries of full[start:stop] >= thr in row-major order, by a dense scan (the contract)."""
    block = full[start:stop]
    r, c = (block >= thr).nonzero(as_tuple=True)
    return r + start, c, block[r, c], (block > 0).sum(0)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("q", [1, 2, 15, 33])
@pytest.mark.parametrize("half", [False, True])
def test_select_is_the_sum_thresholded(backend, q, half):
    rng = np.random.default_rng(40 + q)
    idx, w, table = random_field(rng, 3000, 4, 37, q, half=half)
    full = sparse_weighted_sum(idx, w, table, backend=backend)
    thr = torch.from_numpy(np.quantile(full.numpy(), 0.9, axis=0).astype(np.float32))
    thr[0] = -np.inf                                                   # a column that keeps every row
    if q > 1:
        thr[1] = np.nan                                                # ... and one that keeps none
    for start, stop in [(0, 3000), (5, 2049), (100, 100)]:
        got = kernels.sparse_weighted_sum_select(idx, w, table, thr, rows=(start, stop), backend=backend)
        want = _select_reference(full, thr, start, stop)
        for g, e in zip(got, want, strict=True):
            assert g.dtype == e.dtype and torch.equal(g, e)           # the same bits as the sum
    assert len(got[0]) == 0
    r, c, v, n_pos = kernels.sparse_weighted_sum_select(idx, w, table, thr, backend=backend)
    assert (r[c == 0] == torch.arange(3000)).all()                    # -inf: every row, buffer regrown
    assert torch.equal(n_pos, (full > 0).sum(0))


@pytest.mark.parametrize("wdtype", ["float32", "float16", "uint8"])
@pytest.mark.parametrize("idtype", [torch.int16, torch.int32, torch.int64])
def test_select_in_registers_is_the_scratch_row_kernel(wdtype, idtype):
    """Q = 2..32 runs each row in registers (kernels._select_row): the entries, their bits, the stop
    before a full buffer and the positive counts of the scratch-row kernel (_nb_select), for every weight
    and id dtype; a non-finite table value named only by dead or out-of-range slots changes nothing (the
    dead slots are left by a select, not added as zeros), and a live out-of-range id is still reported."""
    rng = np.random.default_rng(77)
    for q in (2, 9, 32):
        idx, w, table = random_field(rng, 5000, 5, 300, q, half=wdtype == "float16")
        if wdtype == "uint8":
            w = (w.clamp(min=0) * 200).to(torch.uint8)
        idx = idx.clamp(-1, 306).to(idtype)
        table[299] = float("inf")                                         # held by dead slots only
        table[298, 0] = float("nan")
        w[(idx == 299) | (idx == 298)] = 0
        thr = torch.from_numpy(rng.uniform(-0.5, 0.5, q).astype(np.float32))
        got = kernels.sparse_weighted_sum_select(idx, w, table, thr, capacity=64)   # regrown several times
        ii, ww, tt = kernels._numpy_views(*kernels._check_inputs(idx, w, table))
        cap = 5000 * q
        r, c, v = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.float32)
        pos = np.zeros(q, np.int64)
        at, n, bad = kernels._nb_select(kernels._slot_tag(5), ii, ww, kernels._padded_table(tt), q,
                                        thr.numpy(), kernels._NO_IDS, 0, 5000, r, c, v, pos)
        assert at == 5000 and bad == 0 and n > 0
        assert np.array_equal(got[0].numpy(), r[:n]) and np.array_equal(got[1].numpy(), c[:n])
        assert np.array_equal(got[2].numpy().view(np.int32), v[:n].view(np.int32))
        assert np.array_equal(got[3].numpy(), pos)
        live = (w.float() > 0).nonzero()[0]
        idx[live[0], live[1]] = 300                                       # a live slot outside [0, K)
        with pytest.raises(SparseFieldError, match="outside"):
            kernels.sparse_weighted_sum_select(idx, w, table, thr)


def _select_both(idx, w, table, thr, start, stop, cap, ids=None):
    """The 8-row block kernel (_nb_select_regs on _select_table) and the scratch-row kernel (_nb_select)
    called alike: per kernel (stopped, written, bad, rows, cols, value bits, n_pos)."""
    ii, ww, tt = kernels._numpy_views(*kernels._check_inputs(idx, w, table))
    q, tag = tt.shape[1], kernels._slot_tag(ii.shape[1])
    ids = kernels._NO_IDS if ids is None else ids.numpy()
    out = []
    for blocks in (True, False):
        r, c, v = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.float32)
        pos = np.zeros(q, np.int64)
        if blocks:
            tp = kernels._select_table(tt)
            at, n, bad = kernels._nb_select_regs(tag, (0,) * (tp.shape[1] // 8), ii, ww, tp, q, thr.numpy(), ids,
                                                 start, stop, r, c, v, pos)
        else:
            at, n, bad = kernels._nb_select(tag, ii, ww, kernels._padded_table(tt), q, thr.numpy(), ids,
                                            start, stop, r, c, v, pos)
        out.append((at, n, bad, r[:n].copy(), c[:n].copy(), v[:n].view(np.int32).copy(), pos))
    return out


def _assert_same_select(got, want):
    for g, e in zip(got, want, strict=True):
        assert np.array_equal(g, e), (got[:3], want[:3])


@pytest.mark.parametrize("s, q", [(5, 2), (5, 11), (5, 32), (1, 9), (8, 24), (9, 2)])
def test_select_blocks_are_the_scratch_row_kernel(s, q):
    """The 8-row blocks (kernels._select_block) against the one-row scratch kernel (_nb_select), called
    directly: the same entries, value bits, positive counts, bad-id count, and the same stop before a
    full buffer, over ragged ends (blocks start at any row), dead slots (0, negative, NaN weights;
    garbage ids), all-dead rows, live +inf weights, NaN / inf table values (named by live slots, and by
    dead ones only), per-column thresholds -inf / NaN / values, row lists (scattered rows gathered per
    block, 8 consecutive rows read as one), and live ids outside [0, K)."""
    rng = np.random.default_rng(300 + 10 * s + q)
    m, k = 1003, 61                                                   # 125 blocks of 8 and 3 rows
    idx, w, table = random_field(rng, m, s, k, q)
    w[rng.random((m, s)) < 0.05] = float("nan")                       # dead
    w[7, 0], w[500, s - 1] = float("inf"), float("inf")               # live: inf x t, inf / inf
    idx[(w > 0) & ((idx == 3) | (idx == 0))] = 4
    table[3], table[0] = float("inf"), float("nan")                   # named by dead slots only
    idx[w.isnan() & (torch.arange(m)[:, None] % 3 == 0)] = 3
    table[5, 0], table[6, q - 1] = float("nan"), float("-inf")        # named by live slots: NaN sums
    cols = rng.permutation(q)
    thr = torch.from_numpy(rng.uniform(-0.4, 0.4, q).astype(np.float32))
    thr[cols[0]] = float("-inf")                                      # every non-NaN entry kept
    thr[cols[1]] = float("nan")                                       # none kept
    for start, stop in [(0, m), (5, m - 2), (13, 20), (3, 9), (0, 0)]:
        got, want = _select_both(idx, w, table, thr, start, stop, m * q)
        _assert_same_select(got, want)
        assert got[0] == stop and got[2] == 0
    assert len(got[3]) == 0
    got, want = _select_both(idx, w, table, thr, 0, m, m * q)
    assert (got[4] == cols[0]).sum() > 0.9 * m and not np.isin(cols[1], got[4])   # -inf: all but NaN; NaN: none
    everything = torch.full((q,), float("-inf"))                       # a buffer that fills mid-block
    for cap in (8 * q + 3, 8 * q * 7 + q - 1, 3 * q):
        got, want = _select_both(idx, w, table, everything, 2, m, cap)
        _assert_same_select(got, want)
        assert 2 < got[0] < m
    scattered = torch.from_numpy(np.sort(rng.choice(m, 517, replace=False)).astype(np.int64))
    runs = torch.cat([torch.arange(0, 203), torch.arange(210, 300, 2), torch.arange(301, 1003)])  # 8 in a row too
    for ids in (scattered, runs):
        for lo, hi, cap in [(0, len(ids), m * q), (3, 400, m * q), (1, len(ids), 5 * q)]:
            got, want = _select_both(idx, w, table, thr, lo, hi, cap, ids)
            _assert_same_select(got, want)
    live = (w > 0).nonzero()
    idx[live[10, 0], live[10, 1]], idx[live[-9, 0], live[-9, 1]] = k, -5     # live ids outside [0, K)
    got, want = _select_both(idx, w, table, thr, 0, m, m * q)
    _assert_same_select(got, want)
    assert got[2] == 2


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("q", [1, 3, 16])
@pytest.mark.parametrize("half", [False, True])
def test_sum_over_a_row_list_is_those_rows_of_the_sum(backend, q, half):
    """row_ids: rows in any order (repeats allowed), the same bits as the full sum at those rows."""
    rng = np.random.default_rng(90 + q)
    idx, w, table = random_field(rng, 3000, 4, 37, q, half=half)
    full = sparse_weighted_sum(idx, w, table, backend=backend)
    ids = torch.from_numpy(rng.integers(0, 3000, 700).astype(np.int64))
    got = sparse_weighted_sum(idx, w, table, row_ids=ids, backend=backend)
    assert got.shape == (700, q) and torch.equal(got, full[ids])
    strided = torch.arange(0, 3000, 7)
    out = torch.empty(len(strided), q)
    assert sparse_weighted_sum(idx, w, table, out, row_ids=strided, backend=backend) is out
    assert torch.equal(out, full[::7])
    assert sparse_weighted_sum(idx, w, table, row_ids=torch.empty(0, dtype=torch.int64), backend=backend).shape == (0, q)
    with pytest.raises(SparseFieldError, match="row_ids"):
        sparse_weighted_sum(idx, w, table, row_ids=torch.tensor([0, 3000]), backend=backend)
    with pytest.raises(SparseFieldError, match="row_ids"):
        sparse_weighted_sum(idx, w, table, row_ids=ids.int(), backend=backend)
    with pytest.raises(SparseFieldError, match="out"):
        sparse_weighted_sum(idx, w, table, torch.empty(3000, q), row_ids=ids, backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("q", [2, 15])
@pytest.mark.parametrize("half", [False, True])
def test_select_over_a_row_list_is_the_sum_of_those_rows(backend, q, half):
    """row_ids: the listed rows only, the same bits as the full sum at those rows, absolute row ids;
    ``rows`` slices the list; a small capacity hint just regrows the buffer."""
    rng = np.random.default_rng(70 + q)
    idx, w, table = random_field(rng, 4000, 4, 37, q, half=half)
    full = sparse_weighted_sum(idx, w, table, backend=backend)
    thr = torch.from_numpy(np.quantile(full.numpy(), 0.7, axis=0).astype(np.float32))
    ids = torch.from_numpy(np.sort(rng.choice(4000, 900, replace=False)).astype(np.int64))
    for lo, hi in [(0, 900), (13, 400), (50, 50)]:
        r, c, v, n_pos = kernels.sparse_weighted_sum_select(idx, w, table, thr, rows=(lo, hi), row_ids=ids,
                                                            capacity=1, backend=backend)
        sub = full[ids[lo:hi]]
        rr, cc = (sub >= thr).nonzero(as_tuple=True)
        assert torch.equal(r, ids[lo:hi][rr]) and torch.equal(c, cc) and torch.equal(v, sub[rr, cc])
        assert torch.equal(n_pos, (sub > 0).sum(0))
    with pytest.raises(SparseFieldError, match="row_ids"):
        kernels.sparse_weighted_sum_select(idx, w, table, thr, row_ids=ids.flip(0), backend=backend)
    with pytest.raises(SparseFieldError, match="row_ids"):
        kernels.sparse_weighted_sum_select(idx, w, table, thr, row_ids=torch.tensor([3, 4000]), backend=backend)
    with pytest.raises(SparseFieldError, match="row_ids"):
        kernels.sparse_weighted_sum_select(idx, w, table, thr, row_ids=ids.int(), backend=backend)
    with pytest.raises(SparseFieldError, match="rows"):
        kernels.sparse_weighted_sum_select(idx, w, table, thr, rows=(0, 901), row_ids=ids, backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_select_errors(backend):
    rng = np.random.default_rng(5)
    idx, w, table = random_field(rng, 50, 3, 9, 4)
    thr = torch.zeros(4)
    with pytest.raises(SparseFieldError, match="thresholds"):
        kernels.sparse_weighted_sum_select(idx, w, table, torch.zeros(3), backend=backend)
    with pytest.raises(SparseFieldError, match="thresholds"):
        kernels.sparse_weighted_sum_select(idx, w, table, thr.long(), backend=backend)
    with pytest.raises(SparseFieldError, match="rows"):
        kernels.sparse_weighted_sum_select(idx, w, table, thr, rows=(10, 51), backend=backend)
    with pytest.raises(SparseFieldError, match="rows"):
        kernels.sparse_weighted_sum_select(idx, w, table, thr, rows=(20, 10), backend=backend)
    idx2 = idx.clone()
    idx2[10, 0], w[10, 0] = 9, 1.0                                    # a live slot with an id out of range
    with pytest.raises(SparseFieldError, match="idx"):
        kernels.sparse_weighted_sum_select(idx2, w, table, thr, backend=backend)


def test_select_in_row_pieces(monkeypatch):
    """Calls over pieces of the rows (the int32 count guard) give the one-call answer."""
    rng = np.random.default_rng(9)
    idx, w, table = random_field(rng, 2500, 3, 20, 9)
    thr = torch.full((9,), 0.3)
    want = kernels.sparse_weighted_sum_select(idx, w, table, thr, rows=(7, 2500))
    monkeypatch.setattr(kernels, "_SELECT_MAX_ROWS", 301)
    got = kernels.sparse_weighted_sum_select(idx, w, table, thr, rows=(7, 2500))
    assert len(want[0]) > 0 and all(torch.equal(a, b) for a, b in zip(got, want, strict=True))


def test_backend_vocabulary_is_the_engines():
    """"auto" (the default; None means the same) picks numba on CPU; unknown names raise."""
    idx, w, table = random_field(np.random.default_rng(11), 300, 5, 40, 3)
    ref = sparse_weighted_sum(idx, w, table, backend="numba")
    for backend in ("auto", None):
        assert torch.equal(sparse_weighted_sum(idx, w, table, backend=backend), ref)
    with pytest.raises(SparseFieldError, match="backend"):
        sparse_weighted_sum(idx, w, table, backend="gsplat")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
@pytest.mark.parametrize("q", [1, 3, 20])
def test_entry_softmax_matches_float64_and_classify_labels_follow_it(dtype, q):
    """The classification table softmax(T cos) [K, Q] from a float32 / float16 codebook (one fused
    CPU pass) against float64, and classify's labels against a float64 mixture of float64 tables."""
    from embodiedsplat import kernels, semantics

    gen = torch.Generator().manual_seed(q)
    k, d = 500, 96
    book = torch.nn.functional.normalize(torch.randn((k, d), generator=gen), dim=1).to(dtype)
    classes = 3.0 * torch.nn.functional.normalize(torch.randn((q, d), generator=gen), dim=1)   # not unit: normalised
    got = semantics.entry_class_probabilities(book, classes, 100.0)
    unit = classes.double() / classes.double().norm(dim=1, keepdim=True)
    ref = torch.softmax(100.0 * (book.double() @ unit.T), dim=1)
    assert got.shape == (k, q) and got.dtype == torch.float32
    assert float((got.double() - ref).abs().max()) < 1e-5
    assert float((got.double().sum(1) - 1).abs().max()) < 1e-5
    # labels of a map: the argmax of the weighted mixture of table rows
    m = 4000
    idx = torch.randint(0, k, (m, 5), generator=gen, dtype=torch.int32)
    w = torch.rand((m, 5), generator=gen)
    w[torch.rand((m, 5), generator=gen) < 0.3] = 0
    labels, _ = semantics.classify(idx, w, book, classes, 100.0)
    mix = (w.double()[:, :, None] * ref[idx.long()]).sum(1)
    two = mix.topk(min(2, q), 1).values
    firm = (w.sum(1) > 0) & ((two[:, 0] - two[:, -1] > 1e-4) if q > 1 else True)
    assert torch.equal(labels[firm], mix[firm].argmax(1))
    assert bool((labels[w.sum(1) == 0] == -1).all())
    with pytest.raises(SparseFieldError, match="codebook"):
        kernels.entry_softmax(book.double(), classes, 100.0)


@pytest.mark.parametrize("w_dtype", [torch.float32, torch.float16, torch.uint8])
def test_fused_feature_softmax_labels_match_the_materialised_probabilities(w_dtype):
    """classify(rule="feature-softmax") labels on CPU come from a fused kernel: the same labels and
    confidences as the [M, C] probabilities it no longer builds, and as a float64 reference."""
    from embodiedsplat import semantics

    gen = torch.Generator().manual_seed(3)
    m, k, d, c = 6000, 300, 64, 20
    book = torch.nn.functional.normalize(torch.randn((k, d), generator=gen), dim=1)
    classes = torch.nn.functional.normalize(torch.randn((c, d), generator=gen), dim=1)
    idx = torch.randint(0, k, (m, 5), generator=gen, dtype=torch.int32)
    w = torch.rand((m, 5), generator=gen)
    w[torch.rand((m, 5), generator=gen) < 0.3] = 0
    w[:40] = 0
    w = (w * 255).to(torch.uint8) if w_dtype == torch.uint8 else w.to(w_dtype)
    labels, conf = semantics.classify(idx, w, book, classes, 100.0, rule="feature-softmax")
    probs = semantics.classify(idx, w, book, classes, 100.0, return_probs=True, rule="feature-softmax")
    live = (w.float() > 0).any(1)
    assert bool((labels[~live] == -1).all()) and bool((conf[~live] == 0).all())
    ref_conf, ref_lab = probs.max(1)
    two = probs.topk(2, 1).values
    firm = live & (two[:, 0] - two[:, 1] > 1e-5)
    assert torch.equal(labels[firm], ref_lab[firm])
    np.testing.assert_allclose(conf[live].numpy(), ref_conf[live].numpy(), rtol=2e-5, atol=1e-6)  # exp: libm vs torch
    wd = w.double()
    s64 = (wd[:, :, None] * (book.double() @ classes.double().T)[idx.long()]).sum(1)
    s64 = s64 / wd.sum(1, keepdim=True).clamp_min(1e-300)
    p64 = torch.softmax(100.0 * s64, 1)
    np.testing.assert_allclose(conf[live].numpy(), p64[live].max(1).values.numpy(), rtol=1e-4, atol=1e-6)
    assert float((labels[live] == p64[live].argmax(1)).float().mean()) > 0.999
    with pytest.raises(SparseFieldError, match="live slot"):
        semantics.classify(torch.full_like(idx, k + 1), w, book, classes, 100.0, rule="feature-softmax")
