"""The full variant: 3D feature field (GRU fusion, appends), 2D-3D ensemble, state, checkpoints, training."""

from __future__ import annotations

import math

import pytest
import torch

from embodiedsplat import Frame, Intrinsics, MapConfig, OnlineMapper
from embodiedsplat.errors import CheckpointError, ConfigError, EmbeddingSpaceError, StateError
from embodiedsplat.fields import SparseField
from embodiedsplat.full.model import Geometry3DModel, ModelSpec, gaussian_inputs, load_checkpoint, save_checkpoint
from embodiedsplat.full.train import TrainConfig, fused_2d_targets, record_stream, record_windows, train
from embodiedsplat.fusion import pair_with_map, unpaired_in_morton_order
from embodiedsplat.gaussians import local_gaussians

SPACE = "test-space"
D = 8
SPEC = ModelSpec(text_dim=D, latent_dim=8, out_dim=16, channels=(8, 8, 16), voxel_size=0.1, decoder_hidden=16)


def pose(tx: float = 0.0, yaw: float = 0.0) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float64)
    T[0, 3] = tx
    return T


def frame(seed: int, T: torch.Tensor, size: int = 24) -> Frame:
    """A slanted wall with a box in front: three instances with random unit features."""
    g = torch.Generator().manual_seed(seed)
    v, u = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    depth = 2.0 + 0.02 * u.float()
    box = (u > size // 3) & (u < 2 * size // 3) & (v > size // 2)
    depth = torch.where(box, depth - 0.6, depth)
    ids = torch.where(box, 2, torch.where(u < size // 2, 0, 1)).long()
    ids[0, 0] = -1  # a pixel without instance
    feats = torch.nn.functional.normalize(torch.randn(3, D, generator=g), dim=1)
    rgb = (torch.rand(size, size, 3, generator=g) * 255).to(torch.uint8)
    return Frame(rgb, depth, Intrinsics(20.0, 20.0, size / 2, size / 2), T, instance_ids=ids,
                 instance_features=feats, embedding_space=SPACE)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = Geometry3DModel(SPEC)
    path = tmp_path_factory.mktemp("ck") / "tiny.pt"
    save_checkpoint(model, path, [SPACE], {"note": "random init, tests only"})
    return str(path)


def full_config(checkpoint: str, **kw) -> MapConfig:
    return MapConfig(variant="full", full_checkpoint=checkpoint, keyframe_distance=1e-6, stride=1, **kw)


def test_first_keyframe_stores_the_local_features(checkpoint):
    m = OnlineMapper(full_config(checkpoint))
    f = frame(0, pose())
    m.add_frame(f)
    model, _ = load_checkpoint(checkpoint)
    local = local_gaussians(f, m.config)
    entry = torch.where(local.instance >= 0, local.instance, -1)  # codebook ids 0..2 = this frame's instances
    raw = gaussian_inputs(local.colors, local.quats, local.confidence, local.depth, f.pose)
    expect = model.local_features(local.means, raw, entry, m.codebook.features.float(), None)
    got = m.field_3d.features
    assert got.dtype == torch.float16 and got.shape == (len(m), SPEC.out_dim)
    # row r of the 3D field belongs to the Gaussian in row r of the map (the map appends in Morton order)
    order = unpaired_in_morton_order(local, torch.empty(0, dtype=torch.int64))
    torch.testing.assert_close(m.store["means"], local.means[order])
    torch.testing.assert_close(got.float(), expect[order].half().float())


def test_pairs_fuse_with_the_gru_and_appended_gaussians_take_the_local_value(checkpoint):
    m = OnlineMapper(full_config(checkpoint))
    m.add_frame(frame(0, pose()))
    before_means = m.store["means"].clone()
    before = m.field_3d.features.clone()
    f2 = frame(1, pose(tx=0.4, yaw=0.15))  # overlaps part of the first view
    # the expected result, from the same stages run by hand
    model, _ = load_checkpoint(checkpoint)
    local = local_gaussians(f2, m.config)
    li, gi = pair_with_map(before_means, f2.pose, f2.intrinsics, local, m.config)
    assert 0 < li.numel() < len(local)  # some fused, some appended
    entry = torch.where(local.instance >= 0, local.instance + 3, -1)  # frame 2's instances get ids 3..5
    m.add_frame(f2)
    raw = gaussian_inputs(local.colors, local.quats, local.confidence, local.depth, f2.pose)
    gl = model.local_features(local.means, raw, entry, m.codebook.features.float(), (before_means, before.float()))
    g = m.field_3d.features.float()
    M0 = before.shape[0]
    fused = model.fuse(gl[li], before[gi].float()).half().float()
    torch.testing.assert_close(g[gi], fused)
    untouched = torch.ones(M0, dtype=torch.bool)
    untouched[gi] = False
    torch.testing.assert_close(g[:M0][untouched], before[untouched].float())
    new = unpaired_in_morton_order(local, li)   # appended: the local value, in the map's row order
    assert new.numel() == len(local) - li.numel()
    torch.testing.assert_close(m.store["means"][M0:], local.means[new])
    torch.testing.assert_close(g[M0:], gl[new].half().float())


def test_gru_output_differs_from_both_inputs(checkpoint):
    model, _ = load_checkpoint(checkpoint)
    a, b = torch.randn(5, SPEC.out_dim), torch.randn(5, SPEC.out_dim)
    out = model.fuse(a, b)
    assert not torch.allclose(out, a) and not torch.allclose(out, b)
    torch.testing.assert_close(out, model.gru(a, b))


def test_3d_query_equals_the_decoded_cosine(tmp_path):
    # the query's algebra on the decoder's hidden layer gives the cosine with D_sem(g_hat)
    torch.manual_seed(5)
    model = Geometry3DModel(SPEC)
    model.target_mean.copy_(torch.nn.functional.normalize(torch.randn(D), dim=0) * 0.7)
    save_checkpoint(model, tmp_path / "mu.pt", [SPACE])
    m = OnlineMapper(full_config(str(tmp_path / "mu.pt")))
    for i, T in enumerate([pose(), pose(tx=0.3)]):
        m.add_frame(frame(i, T))
    text = torch.nn.functional.normalize(torch.randn(5, D), dim=1)
    expect = m.field_3d.decoded() @ text.T
    assert expect.std() > 0.05  # not a degenerate map
    torch.testing.assert_close(m.field_3d.query(text), expect, atol=1e-5, rtol=0)
    torch.testing.assert_close(m.field_3d.query(text[0]), expect[:, 0], atol=1e-5, rtol=0)


def test_untrained_fusion_is_the_running_mean():
    # the fusion cell starts as (local + global) / 2, so a briefly trained map keeps its features
    model = Geometry3DModel(SPEC)
    a, b = torch.randn(7, SPEC.out_dim), torch.randn(7, SPEC.out_dim)
    torch.testing.assert_close(model.fuse(a, b), (a + b) / 2)
    torch.nn.init.normal_(model.gru.gates.weight)
    assert not torch.allclose(model.fuse(a, b), (a + b) / 2)


def test_linear_init_reproduces_the_local_2d_feature():
    # full-rank case (k = D): D_sem(g_hat) - mu points exactly along s - mu for every instance
    torch.manual_seed(4)
    model = Geometry3DModel(SPEC)
    book = torch.nn.functional.normalize(torch.randn(20, D), dim=1)
    model.target_mean.copy_(book.mean(0))
    assert model.init_linear_path(book) == D
    f = frame(2, pose())
    local = local_gaussians(f, MapConfig(stride=1))
    raw = gaussian_inputs(local.colors, local.quats, local.confidence, local.depth, f.pose)
    entry = torch.where(local.instance >= 0, local.instance + 5, -1)  # rows 5..7 of the book
    out = model.decode(model.local_features(local.means, raw, entry, book, None))
    has = entry >= 0
    mu = model.target_mean
    cos = torch.nn.functional.cosine_similarity(out[has] - mu, book[entry[has]] - mu, dim=1)
    torch.testing.assert_close(cos, torch.ones_like(cos), atol=1e-4, rtol=0)
    # before the initialisation the random networks do not
    fresh = Geometry3DModel(SPEC)
    fresh.target_mean.copy_(mu)
    out0 = fresh.decode(fresh.local_features(local.means, raw, entry, book, None))
    assert torch.nn.functional.cosine_similarity(out0[has] - mu, book[entry[has]] - mu, dim=1).mean() < 0.9


def test_adapter_is_zero_initialised():
    torch.manual_seed(3)
    model = Geometry3DModel(SPEC)
    f = frame(2, pose())
    local = local_gaussians(f, MapConfig(stride=1))
    raw = gaussian_inputs(local.colors, local.quats, local.confidence, local.depth, f.pose)
    book = f.instance_features
    mem = (local.means + 0.01, torch.randn(len(local), SPEC.out_dim))
    torch.testing.assert_close(model.local_features(local.means, raw, local.instance, book, mem),
                               model.local_features(local.means, raw, local.instance, book, None))
    torch.nn.init.normal_(model.unet.adapter1.mlp[2].weight)
    assert not torch.allclose(model.local_features(local.means, raw, local.instance, book, mem),
                              model.local_features(local.means, raw, local.instance, book, None))


def test_ensemble_combines_2d_and_3d_probabilities(checkpoint):
    m = OnlineMapper(full_config(checkpoint, ensemble_tau=0.7))
    for i, T in enumerate([pose(), pose(tx=0.3)]):
        m.add_frame(frame(i, T))
    classes = torch.nn.functional.normalize(torch.randn(4, D, generator=torch.Generator().manual_seed(9)), dim=1)
    p2 = m.classify(classes, return_probs=True, features="2d")
    p3 = m.classify(classes, return_probs=True, features="3d")
    pe = m.classify(classes, return_probs=True, features="ensemble")
    none = ~(m.sparse.sem_w > 0).any(1)
    assert bool(none.any()) and bool((~none).any())
    expect = torch.maximum(p2, p3) ** 0.7 * torch.minimum(p2, p3) ** 0.3
    torch.testing.assert_close(pe, expect)  # the eq. on every Gaussian, not renormalised
    # no 2D semantics: P2D = 0, so the Gaussian abstains (as in "2d") for tau < 1 and takes P3D at tau = 1
    assert bool((p2[none] == 0).all()) and bool((pe[none] == 0).all()) and bool((p3[none] > 0).all())
    assert bool((m.classify(classes, features="ensemble")[0][none] == -1).all())
    torch.testing.assert_close(m.classify(classes, return_probs=True, features="ensemble", tau=1.0),
                               torch.maximum(p2, p3))
    torch.testing.assert_close(p3.sum(1), torch.ones(len(m)))
    labels, conf = m.classify(classes, features="ensemble")
    assert torch.equal(labels, torch.where(none, -1, pe.argmax(1)))
    # queries: 3D cosine in [-1, 1]; ensemble between the two cosines
    q2, q3, qe = (m.query(classes, features=k) for k in ("2d", "3d", "ensemble"))
    assert q3.abs().max() <= 1 + 1e-5
    lo, hi = torch.minimum(q2, q3), torch.maximum(q2, q3)
    assert bool(((qe >= lo - 1e-6) & (qe <= hi + 1e-6)).all())
    torch.testing.assert_close(qe, 0.7 * hi + 0.3 * lo)
    assert bool((q2[none] == 0).all())


def test_full_variant_keeps_the_2d_answers_of_the_fast_variant(checkpoint):
    fast = OnlineMapper(MapConfig(keyframe_distance=1e-6, stride=1))
    full = OnlineMapper(full_config(checkpoint))
    for i, T in enumerate([pose(), pose(tx=0.4, yaw=0.1), pose(tx=-0.3)]):
        fast.add_frame(frame(i, T))
        full.add_frame(frame(i, T))
    classes = torch.nn.functional.normalize(torch.randn(3, D), dim=1)
    torch.testing.assert_close(full.classify(classes, return_probs=True), fast.classify(classes, return_probs=True))
    torch.testing.assert_close(full.query(classes, features="2d"), fast.query(classes))
    assert [type(f) for f in fast.fields] == [SparseField] and fast.field_3d is None
    with pytest.raises(ConfigError, match="variant='full'"):
        fast.classify(classes, features="3d")
    with pytest.raises(ConfigError, match="features"):
        full.query(classes, features="3D")
    st_fast, st_full = fast.stats(), full.stats()
    assert "field_3d_bytes" not in st_fast["memory"]
    assert st_full["memory"]["field_3d_bytes"] == len(full) * SPEC.out_dim * 2
    assert st_full["memory"]["semantic_bytes"] == st_fast["memory"]["semantic_bytes"] + len(full) * SPEC.out_dim * 2
    assert "keyframe.features_3d" in st_full["mean_ms"] and "keyframe.features_3d" not in st_fast["mean_ms"]
    assert "field_3d" not in fast.state_dict()


def test_state_round_trip_with_the_3d_field(checkpoint, tmp_path):
    m = OnlineMapper(full_config(checkpoint))
    for i, T in enumerate([pose(), pose(tx=0.4)]):
        m.add_frame(frame(i, T))
    state = m.state_dict()
    again = OnlineMapper.from_state_dict(state)
    assert torch.equal(again.field_3d.features, m.field_3d.features)
    classes = torch.nn.functional.normalize(torch.randn(3, D), dim=1)
    torch.testing.assert_close(again.classify(classes, return_probs=True, features="ensemble"),
                               m.classify(classes, return_probs=True, features="ensemble"))
    # and it keeps mapping identically
    f3 = frame(5, pose(tx=0.8))
    m.add_frame(f3)
    again.add_frame(f3)
    assert torch.equal(again.field_3d.features, m.field_3d.features)
    # a fast map refuses the state; another checkpoint refuses its 3D features
    with pytest.raises(StateError, match="variant"):
        OnlineMapper(MapConfig(keyframe_distance=1e-6, stride=1)).load_state_dict(state)
    other = tmp_path / "other.pt"
    torch.manual_seed(1)
    save_checkpoint(Geometry3DModel(SPEC), other, [SPACE])
    state["config"]["full_checkpoint"] = str(other)
    with pytest.raises(StateError, match="another checkpoint"):
        OnlineMapper.from_state_dict(state)


def test_checkpoint_errors(checkpoint, tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint file"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="no checkpoint file"):
        OnlineMapper(MapConfig(variant="full", full_checkpoint=str(tmp_path / "missing.pt")))
    bad = tmp_path / "garbage.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else"}, other)
    with pytest.raises(CheckpointError, match="not an embodiedsplat-full3d"):
        load_checkpoint(other)
    ck = torch.load(checkpoint, weights_only=True)
    ck["spec"] = ModelSpec(text_dim=D, latent_dim=8, out_dim=32, channels=(8, 8, 16), voxel_size=0.1,
                           decoder_hidden=16).to_dict()
    torch.save(ck, other)
    with pytest.raises(CheckpointError, match="do not match the spec"):
        load_checkpoint(other)
    ck["spec"] = {"text_dim": D}
    torch.save(ck, other)
    with pytest.raises(CheckpointError, match="spec"):
        load_checkpoint(other)
    # frames from another space / dimension than the checkpoint's: refused before the map changes
    m = OnlineMapper(full_config(checkpoint))
    f = frame(0, pose())
    with pytest.raises(EmbeddingSpaceError, match="trained on"):
        m.add_frame(f.with_perception(f.instance_ids, f.instance_features, "clip-vit-b16"))
    with pytest.raises(EmbeddingSpaceError, match="expects 8"):
        m.add_frame(f.with_perception(f.instance_ids, torch.randn(3, 5), SPACE))
    assert len(m) == 0 and len(m.codebook) == 0


def test_shipped_weights_load_by_default():
    model, info = load_checkpoint(None)
    assert info["spaces"] and model.spec.out_dim == 64
    assert "command" in info["meta"] and info["meta"]["data"]
    m = OnlineMapper(MapConfig(variant="full"))
    assert m.field_3d.spec == model.spec


def test_config_validation():
    with pytest.raises(ConfigError, match="variant"):
        MapConfig(variant="medium")
    with pytest.raises(ConfigError, match="ensemble_tau"):
        MapConfig(ensemble_tau=0.2)
    with pytest.raises(ConfigError, match="full_checkpoint"):
        MapConfig(full_checkpoint="")


def test_fused_targets_are_eq4():
    idx = torch.tensor([[0, 2], [1, 0], [0, 0]], dtype=torch.int32)
    w = torch.tensor([[0.6, 0.2], [0.5, 0.0], [0.0, 0.0]])
    C = torch.randn(3, 4, dtype=torch.float64).float()
    t = fused_2d_targets(idx, w, C)
    torch.testing.assert_close(t[0], (0.6 * C[0] + 0.2 * C[2]) / 0.8)
    torch.testing.assert_close(t[1], C[1])
    assert t[2].abs().sum() == 0


def _tiny_training(seed: int):
    frames = [frame(i, pose(tx=0.15 * i, yaw=0.05 * i)) for i in range(5)]
    cfg = MapConfig(stride=2, keyframe_distance=1e-6)
    streams = [record_stream(frames, cfg)]
    windows = record_windows(frames, 3, cfg, stride_windows=2)
    tc = TrainConfig(seed=seed, stage1_steps=4, stage2_steps=2, window=3, spec=SPEC.to_dict())
    return train(streams, tc, windows)


def test_training_is_deterministic_by_seed_and_lowers_the_loss():
    m1, c1 = _tiny_training(0)
    m2, c2 = _tiny_training(0)
    m3, _ = _tiny_training(1)
    assert c1 == c2 and len(c1["stage1"]) == 4 and len(c1["stage2"]) == 2
    s1, s2, s3 = m1.state_dict(), m2.state_dict(), m3.state_dict()
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    assert any(not torch.equal(s1[k], s3[k]) for k in s1)
    # stage 2 trains the adapter (zero-initialised before)
    assert m1.unet.adapter1.mlp[2].weight.abs().sum() > 0
    assert all(math.isfinite(v) for v in c1["stage1"] + c1["stage2"])
