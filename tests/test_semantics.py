"""Algorithm 1, eq. 4 and eq. 7-8 against the paper's toy example and float64 references."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from embodiedsplat import semantics


def test_toy_example_of_online_fusion():
    # Supp. figure "Toy example of online fusion algorithm": omega_g = 3, omega_l = 1, so the old weights
    # are scaled by 0.75 and the new entry (index 53) enters with 0.25 * Omega_l(i, 0); sort; zero the tail.
    g_idx = torch.tensor([[12, 30, 7, 41, 22, 0]])
    g_w = torch.tensor([[0.4, 0.3, 0.15, 0.1, 0.05, 0.0]], dtype=torch.float64)
    idx, w = semantics.update_sparse_caches(
        g_idx, g_w, torch.tensor([3.0]), torch.tensor([53]), torch.tensor([1.0]), torch.tensor([1.0])
    )
    assert idx.tolist() == [[12, 53, 30, 7, 41, 0]]
    torch.testing.assert_close(w, torch.tensor([[0.3, 0.25, 0.225, 0.1125, 0.075, 0.0]], dtype=torch.float64))


def test_cache_initialisation_keeps_first_entry_when_global_is_empty():
    idx, w = semantics.update_sparse_caches(
        torch.zeros(1, 6, dtype=torch.int64), torch.zeros(1, 6), torch.tensor([0.5]),
        torch.tensor([47]), torch.tensor([0.5]), torch.tensor([0.5]),
    )
    assert idx[0, 0] == 47 and abs(float(w[0, 0]) - 0.25) < 1e-7 and float(w[0, 1:].abs().sum()) == 0.0


def test_rows_without_local_instance_are_unchanged():
    g_idx = torch.tensor([[3, 1, 0]])
    g_w = torch.tensor([[0.6, 0.2, 0.0]])
    idx, w = semantics.update_sparse_caches(g_idx, g_w, torch.tensor([2.0]), torch.tensor([-1]), torch.tensor([1.0]), torch.tensor([1.0]))
    assert torch.equal(idx, g_idx) and torch.equal(w, g_w)


def _reference_algorithm1(g_idx, g_w, g_conf, l_idx, l_w, l_conf):
    """Algorithm 1 written literally for one Gaussian, on Python lists (float64)."""
    I, W = list(g_idx), list(g_w)
    I[-1] = l_idx  # line 1-2
    W = [g_conf / (l_conf + g_conf) * x for x in W]  # line 3
    W[-1] = l_conf / (l_conf + g_conf) * l_w  # line 4
    order = sorted(range(len(W)), key=lambda j: -W[j])  # line 5 (stable)
    W, I = [W[j] for j in order], [I[j] for j in order]
    W[-1], I[-1] = 0.0, 0  # line 6
    return I, W


@settings(max_examples=60, deadline=None)
@given(
    L=st.integers(2, 11),
    P=st.integers(1, 40),
    seed=st.integers(0, 2**31 - 1),
    ties=st.booleans(),
    presorted=st.booleans(),
)
def test_update_matches_per_gaussian_reference(L, P, seed, ties, presorted):
    g = torch.Generator().manual_seed(seed)
    g_w = torch.rand(P, L, generator=g, dtype=torch.float64)
    if ties:  # quantised weights produce ties: the stable order must match the reference
        g_w = (g_w * 4).round() / 4
    g_w[:, -1] = 0
    if presorted:  # the map's caches are always sorted: exercises the insertion path
        g_w = g_w.sort(dim=1, descending=True).values
        g_w[:, -1] = 7.0  # the scratch slot's content must not matter
    g_idx = torch.randint(0, 1000, (P, L), generator=g)
    g_idx[:, -1] = 0
    g_conf = torch.rand(P, generator=g, dtype=torch.float64) * 5 + 0.01
    l_conf = torch.rand(P, generator=g, dtype=torch.float64) + 0.01
    l_w = l_conf.clone()
    l_idx = torch.randint(1000, 2000, (P,), generator=g)
    idx, w = semantics.update_sparse_caches(g_idx, g_w, g_conf, l_idx, l_w, l_conf)
    for p in range(P):
        ref_i, ref_w = _reference_algorithm1(
            g_idx[p].tolist(), g_w[p].tolist(), float(g_conf[p]), int(l_idx[p]), float(l_w[p]), float(l_conf[p])
        )
        torch.testing.assert_close(w[p], torch.tensor(ref_w, dtype=torch.float64), rtol=0, atol=1e-12)
        assert idx[p].tolist() == ref_i


def _random_field(M=500, K=60, D=16, S=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    C = torch.randn(K, D, generator=g)
    C = C / C.norm(dim=1, keepdim=True)
    idx = torch.randint(0, K, (M, S), generator=g, dtype=torch.int64).to(torch.int32)
    w = torch.rand(M, S, generator=g)
    w[w < 0.3] = 0  # dead slots
    w[:7] = 0  # Gaussians without semantics
    return C, idx, w


def test_codebook_similarity_equals_dense_recovery():
    C, idx, w = _random_field()
    t = torch.randn(3, C.shape[1])
    t = t / t.norm(dim=1, keepdim=True)
    fast = semantics.codebook_similarity(idx, w, C, t)  # eq. 8
    # float64 reference of eq. 4 then the inner product
    wn = w.double() / w.double().sum(1, keepdim=True).clamp_min(1e-300)
    rec = (wn[..., None] * C.double()[idx.long()]).sum(1)  # [M, D]
    ref = rec @ t.double().T
    torch.testing.assert_close(fast.double(), ref, rtol=0, atol=1e-5)
    assert fast[:7].abs().max() == 0
    # the dense path normalises the recovered feature: equal up to that norm
    dense = semantics.dense_similarity(idx, w, C, t)
    norm = rec.norm(dim=1, keepdim=True)
    live = norm[:, 0] > 0
    torch.testing.assert_close(dense.double()[live], (ref / norm)[live], rtol=0, atol=1e-5)


def test_single_query_vector_and_classification():
    C, idx, w = _random_field(seed=1)
    t = torch.randn(C.shape[1])
    s1 = semantics.codebook_similarity(idx, w, C, t)
    assert s1.shape == (idx.shape[0],)
    classes = torch.randn(4, C.shape[1])
    probs = semantics.classify(idx, w, C, classes, temperature=10.0, return_probs=True)
    # float64 reference: per-entry softmax, then the renormalised sparse mixture
    tn = classes.double() / classes.double().norm(dim=1, keepdim=True)
    entry = torch.softmax(10.0 * C.double() @ tn.T, dim=1)
    wn = w.double() / w.double().sum(1, keepdim=True).clamp_min(1e-300)
    ref = (wn[..., None] * entry[idx.long()]).sum(1)
    torch.testing.assert_close(probs.double(), ref, rtol=0, atol=1e-5)
    labels, conf = semantics.classify(idx, w, C, classes, temperature=10.0)
    live = w.sum(1) > 0
    assert torch.equal(labels[live], ref.argmax(1)[live])
    assert (labels[~live] == -1).all() and (conf[~live] == 0).all()
    torch.testing.assert_close(probs[live].sum(1), torch.ones(int(live.sum())), atol=1e-5, rtol=0)


def test_codebook_rejects_other_space_and_dimension():
    import pytest

    from embodiedsplat.errors import EmbeddingSpaceError

    cb = semantics.Codebook("cpu")
    ids = cb.append(torch.randn(3, 8) * 5, "a")
    assert ids.tolist() == [0, 1, 2] and torch.allclose(cb.features.norm(dim=1), torch.ones(3))
    assert cb.append(torch.randn(2, 8), "a").tolist() == [3, 4]
    with pytest.raises(EmbeddingSpaceError, match="dimension 9"):
        cb.append(torch.randn(1, 9), "a")
    with pytest.raises(EmbeddingSpaceError, match="'b'"):
        cb.append(torch.randn(1, 8), "b")
    assert len(cb) == 5


def test_feature_softmax_rule_is_the_posterior_of_the_fused_feature():
    C, idx, w = _random_field(seed=2)
    classes = torch.randn(5, C.shape[1])
    probs = semantics.classify(idx, w, C, classes, temperature=20.0, return_probs=True, rule="feature-softmax")
    tn = classes.double() / classes.double().norm(dim=1, keepdim=True)
    wn = w.double() / w.double().sum(1, keepdim=True).clamp_min(1e-300)
    rec = (wn[..., None] * C.double()[idx.long()]).sum(1)
    ref = torch.softmax(20.0 * rec @ tn.T, dim=1)
    live = w.sum(1) > 0
    torch.testing.assert_close(probs.double()[live], ref[live], atol=1e-5, rtol=0)
    assert (probs[~live] == 0).all()
    labels, _ = semantics.classify(idx, w, C, classes, temperature=20.0, rule="feature-softmax")
    assert torch.equal(labels[live], ref.argmax(1)[live]) and (labels[~live] == -1).all()
