"""Shared by the durability tests: a small synthetic scene as wire frames (with supplied perception), and an
exact comparison of two map state dicts."""

from __future__ import annotations

import numpy as np
import torch
from embodiedsplat_client import iter_dataset, pb

D = 8
SPACE = "test-basis"


def make_scene(root, n_frames: int = 40):
    """A 160x120 synthetic scene in the ScanNet export layout (deterministic)."""
    from embodiedsplat.synthetic.generate import SceneSpec, generate_scene

    generate_scene(root, SceneSpec(n_frames=n_frames, width=160, height=120, fx=144.0, fy=144.0))
    return root


def frames_of(root, limit=None) -> list[pb.Frame]:
    """The scene's frames with supplied perception: 4 quadrant instances, basis features rotating with seq."""
    out = []
    for f in iter_dataset(root, limit=limit):
        H, W = 120, 160
        ids = np.zeros((H, W), np.int32)
        ids[:, W // 2:] = 1
        ids[H // 2:, :] += 2
        feats = np.eye(D, dtype=np.float32)[[(f.seq // 10 + k) % D for k in range(4)]]
        f.perception.CopyFrom(pb.SuppliedPerception(
            instance_ids=ids.tobytes(), features=feats.tobytes(), num_instances=4, dim=D, embedding_space=SPACE))
        out.append(f)
    return out


def _strip_timings(state: dict) -> dict:
    """The state dict without the per-stage wall-clock totals (timings, not map content)."""
    state = dict(state)
    if isinstance(state.get("counters"), dict):
        state["counters"] = {k: v for k, v in state["counters"].items() if k != "totals_ms"}
    return state


def state_diff(a, b, path="") -> list[str]:
    """Where two state dicts differ (bit-exact on tensors: dtype, shape and every value)."""
    if path == "" and isinstance(a, dict):
        a, b = _strip_timings(a), _strip_timings(b)
    if isinstance(a, torch.Tensor):
        if not isinstance(b, torch.Tensor) or a.dtype != b.dtype or a.shape != b.shape:
            return [f"{path}: {getattr(a, 'shape', a)} vs {getattr(b, 'shape', b)}"]
        same = torch.equal(a, b) or (a.is_floating_point() and torch.equal(a.isnan(), b.isnan())
                                     and torch.equal(a.nan_to_num(0), b.nan_to_num(0)))
        return [] if same else [f"{path}: values differ"]
    if isinstance(a, dict):
        if not isinstance(b, dict) or a.keys() != b.keys():
            return [f"{path}: keys {sorted(a)} vs {sorted(b) if isinstance(b, dict) else b}"]
        return [d for k in a for d in state_diff(a[k], b[k], f"{path}.{k}")]
    if isinstance(a, (list, tuple)):
        if not isinstance(b, (list, tuple)) or len(a) != len(b):
            return [f"{path}: length {len(a)} vs {len(b) if isinstance(b, (list, tuple)) else b}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in state_diff(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} vs {b!r}"]
