"""Bit-packed codebook (MapConfig(codebook_dtype="int11") etc.): codes against float64, the cosine bound,
state round trips, and a mapper that ingests and answers with it."""

from __future__ import annotations

import math

import pytest
import torch

from embodiedsplat import MapConfig, OnlineMapper, memory, packed_codebook, semantics
from embodiedsplat.errors import ConfigError
from embodiedsplat.packed_codebook import PackedCodebook


def _unit(n: int, d: int, seed: int, outliers: bool = False) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn((n, d), generator=gen, dtype=torch.float64)
    if outliers:  # CLIP-like: a few dimensions far larger than the rest in every row
        x[:, :3] += torch.tensor([14.0, -11.0, 9.0], dtype=torch.float64)
    return torch.nn.functional.normalize(x, dim=1)


def test_rotation_is_orthogonal_and_fixed():
    x = _unit(50, 768, 0)
    y = packed_codebook.rotate(x.float()).double()
    assert float((y.norm(dim=1) - 1).abs().max()) < 1e-6
    assert float((packed_codebook.unrotate(y.float()).double() - x).abs().max()) < 1e-6
    g = torch.randn(768, 768, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    r = packed_codebook.rotate(torch.eye(768)).double()                # rows: R e_i, so R = r.T
    assert float((r @ r.T - torch.eye(768, dtype=torch.float64)).abs().max()) < 1e-5
    assert float(((g @ r.T) @ (g @ r.T).T - g @ g.T).abs().max()) < 1e-6 * float(g.abs().max()) * 768
    s = packed_codebook.rotation_signs(768)
    assert set(s.tolist()) == {-1.0, 1.0} and 300 < int((s > 0).sum()) < 468     # a hash, not all one sign
    assert (packed_codebook.rotation_signs(768) == s).all()                        # deterministic


@pytest.mark.parametrize("bits", packed_codebook.BITS)
def test_numba_codes_are_torchs_bucketize_and_pack_byte_for_byte(bits):
    import numpy as np

    lv = packed_codebook.levels(bits)[1:]
    mid = (lv[1:] + lv[:-1]) / 2                                  # the cell boundaries encode uses
    up = torch.nextafter(mid, torch.tensor(2.0))
    down = torch.nextafter(mid, torch.tensor(-2.0))
    gen = torch.Generator().manual_seed(bits)
    u = torch.cat([mid, up, down, torch.tensor([-1.0, 1.0, 0.0, -0.0, float("nan"), -1.5, 1.5]),
                   torch.rand(3_000, generator=gen) * 2 - 1])  # on, just above and below every boundary
    u = u[torch.randperm(u.numel(), generator=gen)]
    d = 97                                                         # odd: a partial last byte
    u = torch.nn.functional.pad(u, (0, (-u.numel()) % d), value=0.25).reshape(-1, d).contiguous()
    ref = packed_codebook._pack(torch.bucketize(u, mid).to(torch.int32) + 1, bits)
    out = np.full(tuple(ref.shape), 255, np.uint8)
    packed_codebook._codes_numba(u.numpy(), mid.numpy(), packed_codebook._search_hint(bits), bits, out)
    assert torch.equal(torch.from_numpy(out), ref)
    x = _unit(300, 768, bits).float()
    x[0] = 0.0
    assert all(torch.equal(a, b) for a, b in zip(packed_codebook.encode(x, bits, backend="numba"),
                                                 packed_codebook.encode(x, bits, backend="torch"), strict=True))


@pytest.mark.parametrize("bits", [8, 11, 12])
@pytest.mark.parametrize("dim", [768, 384, 10, 1])
def test_codes_are_the_nearest_levels_of_the_rotated_rows(bits, dim):
    x = _unit(300, dim, bits, outliers=dim > 3)
    codes, scale = packed_codebook.encode(x.float(), bits)
    assert codes.dtype == torch.uint8 and codes.shape == (300, math.ceil(dim * bits / 8)) and scale.dtype == torch.float32
    y = packed_codebook.rotate(x.float()).double()                     # float64 reference of the rotated rows
    m = y.abs().amax(1)
    assert torch.allclose(scale.double(), m, rtol=1e-6)
    lv = packed_codebook.levels(bits).double()
    assert lv[2 ** (bits - 1)] == 0 and lv[1] == -1 and lv[-1] == 1 and bool((lv[2:] > lv[1:-1]).all())
    assert torch.allclose(lv[1:], -lv[1:].flip(0))                     # odd: no bias
    c = packed_codebook._unpack(codes, dim, bits).long()               # [n, D] codes in [1, 2^N - 1]
    assert int(c.min()) >= 1 and int(c.max()) <= 2 ** bits - 1
    u = y / m[:, None]
    err = (u - lv[c]).abs()
    for nb in (c - 1, c + 1):                                          # no neighbouring level is nearer
        ok = (nb >= 1) & (nb <= 2 ** bits - 1)
        assert bool(((err <= (u - lv[nb.clamp(1, 2 ** bits - 1)]).abs() + 1e-6) | ~ok).all())
    assert bool((err <= packed_codebook.max_cell(bits) / 2 + 1e-6).all())
    got = packed_codebook.decode_rotated(codes, scale, dim, bits).double()
    assert float((got - lv[c] * scale.double()[:, None]).abs().max()) < 1e-6
    assert bool((got.abs().amax(1) >= m * (1 - 1e-6)).all())                        # the largest is exact
    dec = packed_codebook.decode(codes, scale, dim, bits).double()
    assert float((dec - packed_codebook.unrotate(got.float()).double()).abs().max()) < 1e-6
    again, scale2 = packed_codebook.encode(dec.float(), bits)          # decode -> encode gives the same codes
    assert torch.equal(again, codes) and torch.allclose(scale2, scale, rtol=1e-5)
    t = _unit(3, dim, 9).float()                                       # eq. 7 from the codes (the numba kernel)
    cos = semantics.entry_similarity(PackedCodebook(codes, scale, dim, bits), t).double()
    assert float((cos - got @ packed_codebook.rotate(t).double().T).abs().max()) < 1e-5


@pytest.mark.parametrize("bits", [8, 11])
def test_cosine_error_is_within_the_bound_on_random_inputs(bits):
    x = _unit(2_000, 768, 3, outliers=True)
    t = _unit(9, 768, 4)
    codes, scale = packed_codebook.encode(x.float(), bits)
    book = PackedCodebook(codes, scale, 768, bits)
    got = semantics.entry_similarity(book, t.float()).double()         # [K, Q], the numba kernel
    ref = x @ t.T
    rt = packed_codebook.rotate(t.float()).double()
    cell = packed_codebook.max_cell(bits)                             # |e . R t| <= m cell / 2 * ||R t||_1
    bound = scale.double()[:, None] * cell / 2 * rt.abs().sum(1)[None, :] + 1e-5
    assert bool(((got - ref).abs() <= bound).all())
    err = float((got - ref).abs().max())
    assert err < {8: 4e-3, 11: 4e-4}[bits]
    # the same values one text at a time, and on the torch path (what CUDA runs)
    for c in (0, 5):
        one = semantics.entry_similarity(book, t[c:c + 1].float())[:, 0].double()
        assert float((one - got[:, c]).abs().max()) < 1e-6
    y = packed_codebook.decode_rotated(codes, scale, 768, bits).double()
    assert float((y @ rt.T - got).abs().max()) < 1e-5
    on_torch = packed_codebook.cosines(book, t.float(), backend="torch").double()
    assert float((on_torch - got).abs().max()) < 1e-5


def test_rotation_tames_outlier_dimensions():
    x = _unit(2_000, 768, 5, outliers=True)
    t = _unit(8, 768, 6)
    codes, scale = packed_codebook.encode(x.float(), 8)
    rotated = float((semantics.entry_similarity(PackedCodebook(codes, scale, 768, 8), t.float()).double()
                     - x @ t.T).abs().max())
    s = x.abs().amax(1, keepdim=True) / 127                            # int8 without the rotation
    plain = float(((torch.round(x / s) * s) @ t.T - x @ t.T).abs().max())
    assert rotated < plain / 3


def test_codebook_accounting_matches_its_tensors_and_states_round_trip():
    book = semantics.Codebook("cpu", "int11")
    feats = torch.randn((700, 768), generator=torch.Generator().manual_seed(7))
    book.append(feats[:300])
    book.append(feats[300:])
    assert book.nbytes() == 700 * (1056 + 4) == memory.codebook_bytes(700, 768, "int11")
    assert book.held_nbytes() == book._data.numel() + 4 * book._scale.numel() >= book.nbytes()
    unit = torch.nn.functional.normalize(feats.double(), dim=1)
    assert float((book.features.double() - unit).abs().max()) < 1e-3
    assert torch.equal(book.gather(torch.tensor([5, 699])), book.features[[5, 699]])
    state = book.state_dict()
    assert "features" not in state and state["codes"].dtype == torch.uint8 and state["bits"] == 11 and state["format"] == packed_codebook.FORMAT
    back = semantics.Codebook("cpu", "int11")
    back.load_state_dict(state)
    assert torch.equal(back.stored.codes, book.stored.codes) and torch.equal(back.stored.scale, book.stored.scale)
    as_float = semantics.Codebook("cpu", "float32")                   # a packed state into a float codebook
    as_float.load_state_dict(state)
    assert torch.equal(as_float.features, book.features)
    repacked = semantics.Codebook("cpu", "int11")                      # a float state into a packed codebook
    repacked.load_state_dict(as_float.state_dict())
    assert torch.equal(repacked.stored.codes, book.stored.codes)
    with pytest.raises(ConfigError, match="codebook_dtype"):
        MapConfig(codebook_dtype="int13")


@pytest.fixture(scope="module")
def scene_frames(tmp_path_factory):
    from embodiedsplat.datasets import ScanNetDataset
    from embodiedsplat.synthetic import SceneSpec, generate_scene
    from embodiedsplat.synthetic.perception import Faults, SimulatedPerception

    g = generate_scene(tmp_path_factory.mktemp("scene") / "s", SceneSpec(seed=3, n_frames=8))
    perception = SimulatedPerception(g.root, Faults(), seed=0, device="cpu")
    return [perception.process(f) for f in ScanNetDataset(g.root)], perception


def test_a_mapper_with_a_packed_codebook_ingests_queries_classifies_and_reloads(scene_frames, tmp_path):
    frames, perception = scene_frames
    ref = OnlineMapper(MapConfig(semantic_weight_dtype="uint8", codebook_dtype="float32", keyframe_distance=0.01))
    m = OnlineMapper(MapConfig(semantic_weight_dtype="uint8", codebook_dtype="int11", keyframe_distance=0.01))
    for f in frames[:5]:
        ref.add_frame(f)
        m.add_frame(f)
    assert isinstance(m.gaussians().codebook, PackedCodebook) and len(m.codebook) == len(ref.codebook) > 0
    assert torch.equal(m.sparse.sem_idx, ref.sparse.sem_idx)          # the codebook never steers fusion
    texts = perception.encode_text(["a chair", "a table", "a wall", "the floor", "a lamp", "a bed"])
    assert float((m.query(texts) - ref.query(texts)).abs().max()) <= 2e-3
    classes = torch.nn.functional.normalize(torch.randn((20, texts.shape[1]), generator=torch.Generator().manual_seed(0)), dim=1)
    classes[:6] = texts
    for rule in ("feature-softmax", "entry-softmax"):
        m2 = m if rule == m.config.classify_rule else OnlineMapper.from_state_dict(
            dict(m.state_dict(), config={**m.state_dict()["config"], "classify_rule": rule}))
        r2 = ref if rule == ref.config.classify_rule else OnlineMapper.from_state_dict(
            dict(ref.state_dict(), config={**ref.state_dict()["config"], "classify_rule": rule}))
        la, _ = m2.classify(classes)
        lb, _ = r2.classify(classes)
        assert float((la == lb).float().mean()) >= 0.99
    scores = m.query(texts)
    hit = m.top_k(texts, k=40)
    for c in range(2):                                                 # ranking: score descending, then id
        order = sorted(range(len(m)), key=lambda i: (-float(scores[i, c]), i))[:40]
        assert hit.rows[c].tolist() == order
    mem = m.stats()["memory"]
    assert mem["codebook_bytes"] == m.codebook.nbytes() == len(m.codebook) * (math.ceil(texts.shape[1] * 11 / 8) + 4)
    back = OnlineMapper.from_state_dict(m.state_dict())                # save / load: the same bits, the same answers
    assert torch.equal(back.codebook.stored.codes, m.codebook.stored.codes)
    assert torch.equal(back.query(texts), m.query(texts))
    for f in frames[5:]:                                               # and both go on alike
        m.add_frame(f)
        back.add_frame(f)
    assert torch.equal(back.codebook.stored.codes, m.codebook.stored.codes) and torch.equal(back.query(texts), m.query(texts))
    from embodiedsplat.io.ply import write_ply
    write_ply(tmp_path / "m.ply", m.gaussians(), semantics=True, codebook_path=tmp_path / "cb.npy")
    import numpy as np
    assert np.array_equal(np.load(tmp_path / "cb.npy"), m.codebook.features.numpy())


def test_an_old_float_state_loads_into_a_packed_map():
    from pathlib import Path
    state = torch.load(Path(__file__).parent / "data" / "state_v1_cpu_kernels_sparse.pt", weights_only=False)
    old = OnlineMapper.from_state_dict(state)
    state = dict(state, config={**state["config"], "codebook_dtype": "int11"})
    m = OnlineMapper.from_state_dict(state)
    assert m.codebook.packed and len(m.codebook) == len(old.codebook)
    if len(old.codebook):
        t = old.codebook.features[:3].float()
        assert float((m.query(t) - old.query(t)).abs().max()) <= 2e-3


def test_the_services_query_view_of_a_packed_map_answers_as_the_map(scene_frames):
    pytest.importorskip("embodiedsplat_server")
    from embodiedsplat.search import SearchCache, search
    from embodiedsplat_server.query_view import make_view

    frames, perception = scene_frames
    m = OnlineMapper(MapConfig(semantic_weight_dtype="uint8", codebook_dtype="int11", keyframe_distance=0.01))
    for f in frames[:4]:
        m.add_frame(f)
    view = make_view(m)
    assert isinstance(view.codebook, PackedCodebook) and view.codebook.codes.data_ptr() == m.codebook._data.data_ptr()
    texts = perception.encode_text(["a chair", "a table", "a lamp"])
    cache = SearchCache()
    live = m.top_k(texts, 30, use_index=False)
    for _ in range(3):                                                 # the second search builds the entry index
        got = search(view, texts, 30, revision=view.revision, cache=cache, dense=False)
        assert torch.equal(got.rows, live.rows) and torch.equal(got.scores, live.scores)
    assert cache.nbytes == (0 if cache.index is None else cache.index.nbytes)   # no codebook copy


@pytest.mark.parametrize("kw", [dict(semantic_mode="dense"), dict(variant="full")])
def test_dense_and_full_maps_read_a_packed_codebook(scene_frames, kw):
    frames, perception = scene_frames
    texts = perception.encode_text(["a chair", "a table"])
    feats = ("2d", "3d", "ensemble") if kw.get("variant") == "full" else ("2d",)
    got = {}
    for cb in ("float32", "int11"):
        m = OnlineMapper(MapConfig(codebook_dtype=cb, keyframe_distance=0.01, **kw))
        for f in frames[:3]:
            m.add_frame(f)
        got[cb] = {ft: m.query(texts, features=ft) for ft in feats}
    for ft in feats:                                                   # the 3D networks read decoded entries
        assert float((got["int11"][ft] - got["float32"][ft]).abs().max()) <= 2e-3
