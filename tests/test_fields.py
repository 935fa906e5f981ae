"""The semantic-field protocol: the mapper drives any field through it (a third field needs no mapper change)."""

from __future__ import annotations

import numpy as np
import torch

from embodiedsplat import Frame, Intrinsics, MapConfig, OnlineMapper, fields
from embodiedsplat.fields import DenseField, SemanticField, SparseField
from embodiedsplat.fusion import unpaired_in_morton_order
from embodiedsplat.gaussians import local_gaussians

K = Intrinsics(20.0, 20.0, 11.5, 7.5)
H, W = 16, 24


def plane(z: float, with_ids: bool, seed: int = 0) -> Frame:
    depth = np.full((H, W), z, np.float32)
    rgb = np.full((H, W, 3), 100, np.uint8)
    if not with_ids:
        return Frame(rgb, depth, K, np.eye(4))
    ids = np.zeros((H, W), np.int64)
    ids[:, W // 2:] = 1
    ids[:2] = -1
    g = torch.Generator().manual_seed(seed)
    return Frame(rgb, depth, K, np.eye(4), instance_ids=ids, instance_features=torch.randn(2, 4, generator=g),
                 embedding_space="t")


class ObservationCount:
    """A toy third field: how often each Gaussian received instance evidence, and the sum of the
    local confidences it was fused with (the query answers the count for every text)."""

    state_key = "observations"

    def __init__(self, config, codebook, device, backend="auto"):
        self.count = torch.zeros(0, device=device)
        self.wsum = torch.zeros(0, device=device)

    def __len__(self):
        return int(self.count.shape[0])

    def append(self, entry, confidence):
        self.count = torch.cat([self.count, (entry >= 0).float()])
        self.wsum = torch.cat([self.wsum, torch.where(entry >= 0, confidence, 0.0)])

    def fuse_pairs(self, gi, entry, wl, wg):
        has = entry >= 0
        self.count[gi[has]] += 1
        self.wsum[gi[has]] += wl[has]

    def query(self, text):
        t = torch.as_tensor(text)
        return self.count[:, None].expand(-1, t.shape[0]) if t.ndim == 2 else self.count

    def classify(self, classes, temperature, return_probs=False):
        raise NotImplementedError

    def nbytes(self):
        return self.count.numel() * 4 + self.wsum.numel() * 4

    def view(self):
        return {}

    def state_dict(self):
        return {"count": self.count.clone(), "wsum": self.wsum.clone()}

    def load_state_dict(self, state, num_gaussians):
        self.count, self.wsum = state["count"].clone(), state["wsum"].clone()


def test_a_third_field_plugs_in_without_touching_the_mapper(monkeypatch):
    monkeypatch.setitem(fields.FIELDS_BY_MODE, "sparse", (SparseField, ObservationCount))
    m = OnlineMapper(MapConfig(warmup_frames=10))
    assert isinstance(m.fields[1], ObservationCount) and isinstance(m.fields[1], SemanticField)
    m.add_frame(plane(2.0, True, 0))
    m.add_frame(plane(2.02, True, 1))  # the same surface: every Gaussian fused once
    m.add_frame(plane(2.04, False))  # no perception: geometry fuses, no evidence
    obs = m.fields[1]
    assert len(obs) == len(m) == (H // 2) * (W // 2)
    live = m.gaussians().sem_w[:, 0] > 0
    assert torch.equal(obs.count, torch.where(live, 2.0, 0.0))
    # the fields got the local confidences: wsum = c1 + c2, the geometry's confidence c1 + c2 + c3 (eq. 2b)
    # (the map holds the first frame's Gaussians in the order it appends them: Morton order of their cells)
    first = local_gaussians(plane(2.0, True, 0), m.config, "cpu")
    rows = unpaired_in_morton_order(first, torch.zeros(0, dtype=torch.int64))
    c3 = local_gaussians(plane(2.04, False), m.config, "cpu").confidence[rows]
    torch.testing.assert_close(obs.wsum[live], (m.gaussians().confidence - c3)[live], rtol=1e-5, atol=1e-6)
    assert torch.equal(m.query(torch.randn(3, 4))[:, 0], obs.count)  # the last field answers queries
    assert m.stats()["memory"]["dense_feature_bytes"] == obs.nbytes()
    state = m.state_dict()
    assert torch.equal(state["observations"]["count"], obs.count)
    twin = OnlineMapper.from_state_dict(state)
    assert torch.equal(twin.fields[1].count, obs.count)


def test_dense_field_starts_once_the_codebook_knows_its_dimension():
    m = OnlineMapper(MapConfig(semantic_mode="dense", warmup_frames=10))
    dense = m.fields[-1]
    assert isinstance(dense, DenseField)
    m.add_frame(plane(2.0, False))  # no perception yet: rows are counted, no [M, D] tensor exists
    assert dense.features is None and len(dense) == len(m) and m.gaussians().features is None
    state = m.state_dict()
    assert state["dense"] is None
    m.add_frame(plane(2.02, True))
    f = m.gaussians().features
    assert f is not None and f.shape == (len(m), 4)
    live = m.gaussians().sem_w[:, 0] > 0
    assert bool((f[live].norm(dim=1) > 0).all()) and bool((f[~live] == 0).all())
    # a state saved before D was known continues the same way
    twin = OnlineMapper.from_state_dict(state)
    twin.add_frame(plane(2.02, True))
    torch.testing.assert_close(twin.gaussians().features, f)


def test_state_dict_without_copies_defers_the_per_gaussian_copies(monkeypatch):
    """``state_dict(copy=False)`` (what a server snapshot copies outside its lock): the per-Gaussian tensors
    are deferred copies that give the map as it was at the call, though frames fused into those rows in
    place since; a field whose state_dict has no ``copy`` flag still hands out copies."""
    from embodiedsplat.gaussians import DeferredRows, copy_deferred

    monkeypatch.setitem(fields.FIELDS_BY_MODE, "dense", (SparseField, DenseField, ObservationCount))
    m = OnlineMapper(MapConfig(semantic_mode="dense", warmup_frames=10))
    m.add_frame(plane(2.0, True, 0))
    m.add_frame(plane(2.02, True, 1))
    copied, deferred = m.state_dict(), m.state_dict(copy=False)
    for key in ("means", "confidence", "sem_idx", "sem_w"):
        assert isinstance(deferred["store"][key], DeferredRows)
    assert isinstance(deferred["dense"]["features"], DeferredRows)
    assert isinstance(deferred["observations"]["count"], torch.Tensor)   # no flag: a copy, now
    m.add_frame(plane(2.04, True, 2))                    # the same surface: fused in place
    assert not torch.equal(copied["store"]["means"], m.store["means"][: len(copied["store"]["means"])])
    later = copy_deferred(deferred)
    for key in ("means", "confidence", "sem_idx", "sem_w"):
        assert torch.equal(later["store"][key], copied["store"][key]), key
    assert torch.equal(later["dense"]["features"], copied["dense"]["features"])
    assert torch.equal(later["observations"]["count"], copied["observations"]["count"])
