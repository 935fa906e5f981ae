"""The row-range CPU kernels (one-column sum, fused feature-softmax) against float64 references:
every slot count S (compiled per S), lane edges of Q, the thread split, and bad ids."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import torch
from numba import njit

from embodiedsplat import kernels
from embodiedsplat.kernels import SparseFieldError, sparse_softmax_max, sparse_weighted_sum


def _field(seed, m, s, k, q, dtype=torch.float32):
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, k, size=(m, s))
    w = rng.random((m, s)).astype(np.float32) + 1e-3
    kill = rng.random((m, s)) < 0.3
    w[kill] = np.where(rng.random(int(kill.sum())) < 0.5, 0.0, -1.0)       # dead: 0 or negative
    garbage = kill & (rng.random((m, s)) < 0.5)
    idx[garbage] = np.where(rng.random(int(garbage.sum())) < 0.5, -1, k + 7)  # ignored in dead slots
    w[:5] = 0.0
    w_t = torch.from_numpy(w)
    if dtype == torch.uint8:
        w_t = torch.where(w_t > 0, (w_t * 200 + 1).round(), 0).to(torch.uint8)
    else:
        w_t = w_t.to(dtype)
    table = torch.from_numpy(rng.uniform(-0.4, 0.6, size=(k, q)).astype(np.float32))
    return torch.from_numpy(idx.astype(np.int32)), w_t, table


def _scores64(idx, w, table):
    """[M, Q] float64 renormalised sums over live slots (0 for rows without one), and [M] live."""
    wd = w.double()
    live = wd > 0
    wl = torch.where(live, wd, 0.0)
    ids = torch.where(live, idx.long(), 0)
    acc = (wl[:, :, None] * table.double()[ids]).sum(1)
    tot = wl.sum(1)
    return torch.where(tot[:, None] > 0, acc / tot.clamp_min(1e-300)[:, None], 0.0), tot > 0


@pytest.mark.parametrize("s", [1, 2, 5, 7])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.uint8])
def test_one_column_sum_matches_float64_for_every_slot_count(s, dtype, monkeypatch):
    idx, w, table = _field(s, 9000, s, 61, 1, dtype)
    ref, _ = _scores64(idx, w, table)
    got = sparse_weighted_sum(idx, w, table)
    assert got.shape == (9000, 1) and got.dtype == torch.float32
    assert float((got.double() - ref).abs().max()) < 1e-6
    monkeypatch.setattr(kernels, "_MIN_ROWS_PER_THREAD", 100)           # split over threads: the same bits
    prev = numba.get_num_threads()
    try:
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        assert torch.equal(sparse_weighted_sum(idx, w, table), got)
        rows = torch.randint(0, 9000, (3000,), generator=torch.Generator().manual_seed(s))
        assert torch.equal(sparse_weighted_sum(idx, w, table, row_ids=rows), got[rows])
    finally:
        numba.set_num_threads(prev)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.uint8])
def test_one_column_row_blocks_match_the_scalar_rows_for_every_id_width(dtype):
    """Rows in order go 8 per SIMD step (a tail of 3 here), listed rows one at a time: the same bits,
    whatever the id dtype (int16 / int64 lanes differ from int32 ones in the block code)."""
    idx, w, table = _field(11, 1003, 5, 300, 1, dtype)
    ref, _ = _scores64(idx, w, table)
    got = sparse_weighted_sum(idx, w, table)
    assert float((got.double() - ref).abs().max()) < 1e-6
    rows = torch.arange(1003)
    assert torch.equal(sparse_weighted_sum(idx, w, table, row_ids=rows), got)          # the scalar loop
    for ids in (idx.to(torch.int16), idx.to(torch.int64)):
        assert torch.equal(sparse_weighted_sum(ids, w, table), got)
    out = torch.full((1003, 1), 7.0)
    assert sparse_weighted_sum(idx, w, table, out=out) is out and torch.equal(out, got)


def test_one_column_bad_ids_are_counted_exactly_and_empty_codebooks():
    idx, w, table = _field(3, 2000, 5, 40, 1)
    live = w > 0
    bad_idx = idx.clone()
    pos = live.nonzero()[:7]
    bad_idx[pos[:4, 0], pos[:4, 1]] = 40                               # == K
    bad_idx[pos[4:, 0], pos[4:, 1]] = -3                               # negative
    with pytest.raises(SparseFieldError, match=r"7 live slot\(s\)"):
        sparse_weighted_sum(bad_idx, w, table)
    empty = torch.zeros((0, 1))
    with pytest.raises(SparseFieldError, match="live slot"):
        sparse_weighted_sum(idx, w, empty)
    assert torch.equal(sparse_weighted_sum(idx, torch.zeros_like(w), empty), torch.zeros((2000, 1)))


@njit
def _exp2_rows(x, out):
    terms = np.zeros(kernels._LANES, np.float32)
    for i in range(x.shape[0]):
        kernels._exp2_terms(x[i], 0, np.float32(1.0), np.float32(0.0), np.float32(1.0), terms)
        out[i] = terms


def test_vector_exp2_against_float64():
    """The softmax's 2^y (8 lanes): relative error <= 2e-7 down to 2^-125, clamped below (never a
    term that changes a sum >= 1), and 2^0 = 1 exactly (the max's own term)."""
    rng = np.random.default_rng(0)
    x = (-rng.random((50_000, 8)) * 140).astype(np.float32)
    x[:500] = 0.0
    x[500:2000] = (-rng.random((1500, 8)) * 1e-3).astype(np.float32)                 # near 0: r tiny
    x[2000:3000] = -np.round(rng.random((1000, 8)) * 30).astype(np.float32) - 0.5    # rounding ties of n
    out = np.empty_like(x)
    _exp2_rows(x, out)
    ref = np.exp2(x.astype(np.float64))
    ok = x >= -125
    assert np.max(np.abs(out[ok] - ref[ok]) / ref[ok]) < 2e-7
    assert np.all(out[~ok] <= 2.0**-125) and np.all(out[~ok] > 0)
    assert np.all(out[:500] == 1.0)


@pytest.mark.parametrize("q", [1, 7, 8, 9, 20, 33, 70])   # 70: past the in-register row kernel (Q <= 64)
@pytest.mark.parametrize("s", [2, 5])
@pytest.mark.parametrize("dtype", [torch.float32, torch.uint8])
def test_softmax_max_matches_float64(q, s, dtype, monkeypatch):
    idx, w, table = _field(10 * q + s, 6000, s, 53, q, dtype)
    table[7, : min(q, 3)] = 0.25                                          # exact ties: the first column wins
    ref, live = _scores64(idx, w, table)
    p64 = torch.softmax(100.0 * ref, 1)
    labels, conf = sparse_softmax_max(idx, w, table, 100.0)
    assert bool((labels[~live] == -1).all()) and bool((conf[~live] == 0).all())
    srt = ref.sort(1, descending=True).values
    firm = live & ((srt[:, 0] - srt[:, 1] > 1e-5) if q > 1 else True)
    assert torch.equal(labels[firm], ref[firm].argmax(1))
    np.testing.assert_allclose(conf[live].numpy(), p64[live].max(1).values.numpy(), rtol=2e-5, atol=1e-7)
    # ties in float32: the first of the columns that score the row's maximum (as a scalar argmax)
    s32 = sparse_weighted_sum(idx, w, table)
    first = (s32 == s32.max(1, keepdim=True).values).float().argmax(1)
    assert torch.equal(labels[live], first[live])
    monkeypatch.setattr(kernels, "_MIN_ROWS_PER_THREAD", 100)
    prev = numba.get_num_threads()
    try:
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        l2, c2 = sparse_softmax_max(idx, w, table, 100.0)
    finally:
        numba.set_num_threads(prev)
    assert torch.equal(l2, labels) and torch.equal(c2, conf)


@pytest.mark.parametrize("q", [1, 9, 20, 64])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.uint8])
def test_softmax_row_kernel_matches_the_wide_kernel(q, dtype):
    """The in-register row kernel (Q <= 64, two rows per step, a dead or bad slot adding +0.0) and the
    scratch-array kernel for wide tables do the same arithmetic: identical labels and confidences,
    bad ids counted the same."""
    idx, w, table = _field(q, 2001, 5, 90, q, dtype)
    idx[(w > 0).nonzero()[:3].unbind(1)] = 90                              # 3 bad live ids
    ii, ww, tt = kernels._numpy_views(idx, w, table)
    tp = kernels._padded_table(tt)
    got, ref = [], []
    tags = (kernels._slot_tag(5), kernels._slot_tag(tp.shape[1] // 8))
    for out, call in ((got, lambda *a: kernels._nb_softmax_rows(*tags, *a)),
                      (ref, lambda *a: kernels._nb_softmax_max(kernels._slot_tag(5), *a))):
        labels, values = np.empty(2001, np.int64), np.empty(2001, np.float32)
        bad = call(ii, ww, tp, q, np.float32(100.0), 0, 2001, labels, values)
        out.extend([bad, labels, values])
    assert got[0] == ref[0] == 3
    assert np.array_equal(got[1], ref[1]) and np.array_equal(got[2], ref[2])


@pytest.mark.parametrize("q", [1, 7, 20, 64])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_entry_cosines_match_float64_whatever_batch_a_text_comes_in(q, dtype):
    """The eq. 7 table kernel (rows 4 at a time, a tail of 3 here; 100 dimensions: 3 full blocks of
    32 and a part; Q = 1: the row-dot kernel) against a float64 matmul; a column gives the same bits
    in any batch of >= 2."""
    gen = torch.Generator().manual_seed(q)
    cb = torch.nn.functional.normalize(torch.randn(1003, 100, generator=gen), dim=1).to(dtype)
    t = torch.nn.functional.normalize(torch.randn(q, 100, generator=gen), dim=1)
    got = kernels.entry_cosines(cb, t)
    assert got.shape == (1003, q) and got.dtype == torch.float32 and got.is_contiguous()
    assert float((got.double() - cb.double() @ t.double().T).abs().max()) < 1e-6
    if q >= 3:                                                            # a batch of two: the same columns
        assert torch.equal(kernels.entry_cosines(cb, t[q - 2 :]), got[:, q - 2 :])
    with pytest.raises(SparseFieldError, match="Q <= 64"):
        kernels.entry_cosines(cb, torch.zeros(65, 100))
    with pytest.raises(SparseFieldError, match="float32 or float16"):
        kernels.entry_cosines(cb.double(), t)


@pytest.mark.parametrize("q", [3, 12, 20, 29, 64])
@pytest.mark.parametrize("dtype,id_dtype", [(torch.float32, torch.int32), (torch.float16, torch.int64),
                                            (torch.uint8, torch.int16)])
def test_fused_softmax_near_ties_dead_slots_and_tails_against_float64(q, dtype, id_dtype, monkeypatch):
    """The fused feature-softmax on rows built to be hard: near-ties (columns a few float32 ulps apart,
    and exact ties), dead slots (0, negative, NaN weights, garbage ids), rows without a live slot, and
    row counts that leave a tail of < 8 rows. Labels are exactly the first argmax of
    sparse_weighted_sum's float32 scores (the engine's tie rule); confidences are within 1.5e-6 of the
    float64 softmax of those scores; a thread split gives the same bits."""
    rng = np.random.default_rng(q)
    m, s, k = 4003, 5, 97
    base = rng.uniform(-0.3, 0.7, size=(k, 1)).astype(np.float32)
    table = base + rng.uniform(-0.02, 0.02, size=(k, q)).astype(np.float32)
    near = rng.random(k) < 0.5                                            # two columns a few ulps apart
    c1 = table.argmax(1)                                                  # each entry's top column
    c2 = (c1 + 1 + rng.integers(0, max(1, q - 1), k)) % q
    bump = np.nextafter(table[np.arange(k), c1], np.float32(2), dtype=np.float32)
    table[near, c2[near]] = np.where(rng.random(int(near.sum())) < 0.5, bump[near], table[near, c1[near]])
    idx = rng.integers(0, k, size=(m, s))
    same = rng.random(m) < 0.3                                            # one entry in every live slot
    idx[same] = idx[same, :1]
    w = rng.random((m, s)).astype(np.float32) + 1e-3
    dead = rng.random((m, s)) < 0.25
    w[dead] = rng.choice(np.array([0.0, -1.0, np.nan], np.float32), int(dead.sum()))
    idx[dead & (rng.random((m, s)) < 0.5)] = k + 3                        # ignored: the slot is dead
    w[rng.random(m) < 0.02] = 0.0                                         # rows without a live slot
    w_t = torch.from_numpy(w)
    if dtype == torch.uint8:                                              # quantised: 0 for every dead slot
        w_t = torch.where(w_t > 0, (w_t * 200 + 1).round(), 0).to(torch.uint8)
    idx_t, w_t, table_t = torch.from_numpy(idx).to(id_dtype), w_t.to(dtype), torch.from_numpy(table)
    labels, conf = sparse_softmax_max(idx_t, w_t, table_t, 100.0)
    s32 = sparse_weighted_sum(idx_t, w_t, table_t)
    live = (w_t.float() > 0).any(1)
    assert bool((labels[~live] == -1).all()) and bool((conf[~live] == 0).all())
    first = (s32 == s32.max(1, keepdim=True).values).float().argmax(1)
    assert torch.equal(labels[live], first[live])
    srt = s32.sort(1, descending=True).values
    assert int((live & (srt[:, 0] - srt[:, 1] < 1e-6)).sum()) > 50           # the near-ties are there
    p64 = torch.softmax(100.0 * s32.double(), 1).max(1).values
    assert float((conf.double() - p64)[live].abs().max()) < 1.5e-6
    monkeypatch.setattr(kernels, "_MIN_ROWS_PER_THREAD", 100)
    prev = numba.get_num_threads()
    try:
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        for rows in (m, 1001, 7):                                         # tails of 3, 1 and 7 rows
            l2, c2_ = sparse_softmax_max(idx_t[:rows], w_t[:rows], table_t, 100.0)
            assert torch.equal(l2, labels[:rows]) and torch.equal(c2_, conf[:rows])
    finally:
        numba.set_num_threads(prev)


# --------------------------------------------------------------------------------------------
# the int16 table (sparse_softmax_max(quantize=True), the default past 256 KiB of float32 table)
# --------------------------------------------------------------------------------------------


def _hard_rows(seed, m, s, k, q, dtype=torch.float32, id_dtype=torch.int32, spread=0.7):
    """Rows built to be hard for a quantised table: entries whose rows sit at very different levels
    (the per-entry shift), columns a few float32 ulps apart or equal, one entry repeated in every slot,
    dead slots (0, negative, NaN weights, garbage ids), rows without a live slot."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-spread, spread, size=(k, 1)).astype(np.float32)
    table = base + rng.uniform(-0.15, 0.15, size=(k, q)).astype(np.float32)
    near = rng.random(k) < 0.4
    c1 = table.argmax(1)
    c2 = (c1 + 1 + rng.integers(0, max(1, q - 1), k)) % q
    bump = np.nextafter(table[np.arange(k), c1], np.float32(2), dtype=np.float32)
    table[near, c2[near]] = np.where(rng.random(int(near.sum())) < 0.5, bump[near], table[near, c1[near]])
    idx = rng.integers(0, k, size=(m, s))
    same = rng.random(m) < 0.3
    idx[same] = idx[same, :1]
    w = rng.random((m, s)).astype(np.float32) + 1e-3
    dead = rng.random((m, s)) < 0.25
    w[dead] = rng.choice(np.array([0.0, -1.0, np.nan], np.float32), int(dead.sum()))
    idx[dead & (rng.random((m, s)) < 0.5)] = k + 3
    w[rng.random(m) < 0.02] = 0.0
    w_t = torch.from_numpy(w)
    if dtype == torch.uint8:
        w_t = torch.where(w_t > 0, (w_t * 200 + 1).round(), 0).to(torch.uint8)
    return torch.from_numpy(idx).to(id_dtype), w_t.to(dtype), torch.from_numpy(table)


def _log_conf_error(conf, idx, w, table, temperature):
    """max |ln conf - ln p| over live rows, p the float64 softmax max of float64 scores."""
    ref, live = _scores64(idx, w, table)
    p = torch.softmax(temperature * ref, 1).max(1).values
    return float((conf.double()[live].log() - p[live].log()).abs().max())


@pytest.mark.parametrize("q", [2, 7, 9, 20, 29, 64])
@pytest.mark.parametrize("dtype,id_dtype", [(torch.float32, torch.int32), (torch.float16, torch.int64),
                                            (torch.uint8, torch.int16)])
def test_quantized_table_gives_the_float32_kernels_labels(q, dtype, id_dtype, monkeypatch):
    """On the int16 table every label is the float32 kernel's (the first argmax of sparse_weighted_sum's
    float32 scores), near-ties included: those rows are recomputed. Confidences are within the stated
    bound of the float64 softmax (and really come from the int16 table: not the float32 kernel's bits);
    a thread split gives the same bits."""
    m, s, k = 6003, 5, 211
    idx, w, table = _hard_rows(q, m, s, k, q, dtype, id_dtype)
    ref_l, ref_c = sparse_softmax_max(idx, w, table, 100.0, quantize=False)
    labels, conf = sparse_softmax_max(idx, w, table, 100.0, quantize=True)
    assert torch.equal(labels, ref_l)
    s32 = sparse_weighted_sum(idx, w, table)
    live = (w.float() > 0).any(1)
    first = (s32 == s32.max(1, keepdim=True).values).float().argmax(1)
    assert torch.equal(labels[live], first[live]) and bool((labels[~live] == -1).all())
    assert bool((conf[~live] == 0).all())
    srt = s32.sort(1, descending=True).values
    d = kernels.quantization_bound(table, s)
    assert d is not None and 0 < d < 1e-4
    assert int((live & (srt[:, 0] - srt[:, 1] < d)).sum()) > 50                 # near-ties inside the quantum
    err = _log_conf_error(conf, idx, w, table, 100.0)
    assert err <= 100.0 * d + 1.1e-4
    assert not torch.equal(conf, ref_c)                                         # the int16 path ran
    monkeypatch.setattr(kernels, "_MIN_ROWS_PER_THREAD", 100)
    prev = numba.get_num_threads()
    try:
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        for rows in (m, 1001, 7):
            l2, c2 = sparse_softmax_max(idx[:rows], w[:rows], table, 100.0, quantize=True)
            assert torch.equal(l2, labels[:rows]) and torch.equal(c2, conf[:rows])
    finally:
        numba.set_num_threads(prev)


@pytest.mark.parametrize("temperature", [1.0, 100.0, 1000.0])
def test_quantized_table_random_rows_against_float64(temperature):
    """Random tables (cosine-like, wide and narrow rows) and weights: labels agree with the float64
    argmax except where the float64 top-2 margin is within float32 rounding (1e-6), and equal the float32
    kernel's everywhere; |ln conf - ln p64| within temperature * e + 1.1e-4, which at T = 100 is ~1e-3."""
    rng = np.random.default_rng(int(temperature))
    m, s, k, q = 20000, 5, 3000, 20
    table = np.clip(rng.normal(0.2, 0.1, size=(k, q)), -1, 1).astype(np.float32)
    table[: k // 3] *= 0.05                                                    # narrow rows beside wide ones
    idx = torch.from_numpy(rng.integers(0, k, size=(m, s)).astype(np.int32))
    w = torch.from_numpy((rng.random((m, s)) * (rng.random((m, s)) > 0.2)).astype(np.float32))
    t = torch.from_numpy(table)
    labels, conf = sparse_softmax_max(idx, w, t, temperature, quantize=True)
    ref_l, _ = sparse_softmax_max(idx, w, t, temperature, quantize=False)
    assert torch.equal(labels, ref_l)
    ref, live = _scores64(idx, w, t)
    srt = ref.sort(1, descending=True).values
    firm = live & (srt[:, 0] - srt[:, 1] > 1e-6)
    assert torch.equal(labels[firm], ref[firm].argmax(1))
    e = kernels.quantization_bound(t, s)
    assert _log_conf_error(conf, idx, w, t, temperature) <= temperature * e + 1.1e-4


def test_quantize_default_follows_the_table_size_and_degenerate_tables_stay_float32(monkeypatch):
    """quantize=None: a float32 table up to _EXACT_TABLE_BYTES runs as it is (the float32 kernel's bits),
    a larger one on int16 codes; one column, rows constant across columns, non-finite tables and
    overflowing weights never use the codes (the same bits as quantize=False)."""
    idx, w, table = _hard_rows(5, 3001, 5, 97, 20)
    exact = sparse_softmax_max(idx, w, table, 100.0, quantize=False)
    small = sparse_softmax_max(idx, w, table, 100.0)
    assert torch.equal(small[0], exact[0]) and torch.equal(small[1], exact[1])
    monkeypatch.setattr(kernels, "_EXACT_TABLE_BYTES", table.numel() * 4 - 1)
    big = sparse_softmax_max(idx, w, table, 100.0)
    assert torch.equal(big[0], exact[0]) and not torch.equal(big[1], exact[1])
    one = table[:, :1].contiguous()
    assert kernels.quantization_bound(one, 5) is None
    flat = torch.full((97, 20), 0.3)
    assert kernels.quantization_bound(flat, 5) is None
    for t in (one, flat):
        a, b = sparse_softmax_max(idx, w, t, 100.0, quantize=True), sparse_softmax_max(idx, w, t, 100.0, quantize=False)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    huge = torch.where(w.float() > 0, w.float() * 1e36, w.float())              # sums overflow float32
    a = sparse_softmax_max(idx, huge, table, 100.0, quantize=True)
    b = sparse_softmax_max(idx, huge, table, 100.0, quantize=False)
    assert torch.equal(a[0], b[0])
    with pytest.raises(SparseFieldError, match="quantize"):
        sparse_softmax_max(idx, w, table, 100.0, quantize="yes")


def test_quantized_table_counts_bad_ids():
    idx, w, table = _hard_rows(9, 2000, 5, 90, 20)
    bad = idx.clone()
    pos = ((w.float() > 0) & (idx < 90)).nonzero()[:5]
    bad[pos[:, 0], pos[:, 1]] = 90
    with pytest.raises(SparseFieldError, match=r"5 live slot\(s\)"):
        sparse_softmax_max(bad, w, table, 100.0, quantize=True)
