"""Deferred copies of the map (``OnlineMapper.state_dict(copy=False)``): copy-on-write snapshots that a
server takes while frames keep changing the map. A copy made later (or while frames are fused, in another
thread) must be bit-identical to ``state_dict()`` at the call."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from embodiedsplat import Frame, Intrinsics, MapConfig, OnlineMapper
from embodiedsplat.errors import StateError
from embodiedsplat.gaussians import DeferredRows, GaussianStore, copy_deferred, release_deferred

K = Intrinsics(40.0, 40.0, 23.5, 17.5)
H, W = 36, 48


def frame(i: int, seed: int, ids: bool = True) -> Frame:
    """A keyframe of a noisy wall at one of 3 poses: the 4th frame on revisits (fuses in place) and adds
    new rows; 3 instances with fresh random features (the codebook grows)."""
    rng = np.random.default_rng(seed)
    pose = np.eye(4)
    pose[0, 3] = 0.6 * (i % 3)
    depth = (2.0 + 0.05 * rng.standard_normal((H, W))).astype(np.float32)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    if not ids:
        return Frame(rgb, depth, K, pose)
    inst = np.repeat(np.arange(3), W // 3)[None].repeat(H, 0)
    return Frame(rgb, depth, K, pose, instance_ids=inst,
                 instance_features=torch.from_numpy(rng.standard_normal((3, 8)).astype(np.float32)),
                 embedding_space="t")


def _equal(a, b, path=""):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, path
        assert torch.equal(a, b), f"{path}: values differ"
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            if k != "totals_ms":
                _equal(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _equal(x, y, f"{path}[{i}]")
    else:
        assert a == b, path


CONFIGS = {
    "sparse": MapConfig(keyframe_distance=0.1, warmup_frames=0),
    "quantised": MapConfig(keyframe_distance=0.1, warmup_frames=0, semantic_weight_dtype="uint8"),
    "dense": MapConfig(keyframe_distance=0.1, warmup_frames=0, semantic_mode="dense"),
}


@pytest.mark.parametrize("backend", ["auto", "torch"])
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_a_deferred_copy_is_the_map_at_the_call_after_frames_fused_in_place(name, backend):
    m = OnlineMapper(CONFIGS[name], backend=backend)
    for i in range(4):
        m.add_frame(frame(i, i))
    expected = m.state_dict()
    deferred = m.state_dict(copy=False)
    n = len(m)
    for i in range(4, 9):                              # revisits: in-place fusion; new rows appended
        report = m.add_frame(frame(i, i))
        assert report.keyframe and report.num_fused > 0
    m.remove_floaters()                                # every opacity, in place
    if name != "dense":                                # the codebook grew past the rows the copy shares
        assert len(m.codebook) > deferred["codebook"]["features"].shape[0] > 0
    assert len(m) > n and not torch.equal(m.store["means"][:n], expected["store"]["means"])
    assert not torch.equal(m.store["confidence"][:n], expected["store"]["confidence"])
    after = m.state_dict()
    _equal(copy_deferred(deferred), expected)
    _equal(m.state_dict(), after)                      # the map itself is unchanged by the copy
    with pytest.raises(StateError, match="copied or released"):
        deferred["store"]["means"].copy()              # once only: later it could not be exact


def test_deferred_copies_made_in_another_thread_while_frames_stream_in_are_exact():
    """Frames fused while another thread copies (each a snapshot of the map at its call)."""
    m = OnlineMapper(CONFIGS["sparse"])
    for i in range(3):
        m.add_frame(frame(i, i))
    results, threads = [], []
    for k in range(6):
        expected, deferred = m.state_dict(), m.state_dict(copy=False)
        t = threading.Thread(target=lambda e=expected, d=deferred: results.append((e, copy_deferred(d))))
        t.start()
        threads.append(t)
        for j in range(2):
            m.add_frame(frame(3 + 2 * k + j, 100 + 2 * k + j))
    for t in threads:
        t.join(60)
    assert len(results) == 6
    for expected, got in results:
        _equal(got, expected)


def test_the_writer_saves_each_row_once_and_nothing_after_the_copy_or_a_release():
    store = GaussianStore({"x": ((2,), torch.float32), "y": ((), torch.int32)}, "cpu")
    store.append(x=torch.arange(20, dtype=torch.float32).reshape(10, 2), y=torch.arange(10, dtype=torch.int32))
    deferred = store.state_dict(copy=False)
    snap = deferred["x"]._snapshot
    rows = torch.tensor([1, 3, 12])                    # a row past the snapshot's 10 needs nothing
    store.append(x=torch.zeros((5, 2)), y=torch.zeros(5, dtype=torch.int32))
    store.will_write(rows)
    store["x"][rows] = -1.0
    store["y"][rows] = -1
    store.will_write(torch.tensor([1, 4]))             # row 1 was saved already: its first value stays
    store["x"][torch.tensor([1, 4])] = -2.0
    assert [sum(r.numel() for r, _ in snap.saved[k]) for k in ("x", "y")] == [3, 3]
    store.reserve(store.capacity + 1)                   # a new buffer: the old one is never written again
    store.will_write(torch.tensor([5]))
    store["x"][5] = -3.0
    assert [sum(r.numel() for r, _ in snap.saved[k]) for k in ("x", "y")] == [3, 3]
    assert torch.equal(deferred["x"].copy(), torch.arange(20, dtype=torch.float32).reshape(10, 2))
    assert snap.saved["x"] == [] and snap.pending == {"y"}
    release_deferred(deferred)                          # y: given up
    store.will_write(None)
    assert store._snapshots == [] and snap.saved["y"] == []
    with pytest.raises(StateError):
        deferred["y"].copy()
    assert isinstance(deferred["y"], DeferredRows) and deferred["y"].shape == (10,)


def test_track_writes_collects_the_announced_rows_until_closed():
    """``GaussianStore.track_writes``: the rows every ``will_write`` announced since the last take (repeats
    kept); None after a ``will_write(None)``; nothing once closed (the store then drops it). A deferred copy
    open at the same time still gets its rows."""
    store = GaussianStore({"x": ((2,), torch.float32)}, "cpu")
    store.append(x=torch.zeros((10, 2)))
    tracker = store.track_writes()
    deferred = store.state_dict(copy=False)
    assert tracker.take().tolist() == []
    store.will_write(torch.tensor([7, 2, 7]))
    store.will_write(torch.tensor([3]))
    store["x"][torch.tensor([2, 3, 7])] = 1.0
    assert tracker.take().tolist() == [7, 2, 7, 3]
    assert tracker.take().tolist() == []               # a new period
    store.will_write(torch.tensor([1]))
    store.will_write(None)
    store.will_write(torch.tensor([4]))
    assert tracker.take() is None                      # every row may have changed
    assert torch.equal(deferred["x"].copy(), torch.zeros((10, 2)))
    tracker.close()
    store.will_write(torch.tensor([5]))
    assert tracker.take().tolist() == [] and tracker not in store._snapshots
