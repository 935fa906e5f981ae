"""Training data of the full variant: perceived frames of synthetic scenes and of real 7-Scenes frames.

* synthetic: scenes generated with training seeds (default 200-204; the benchmarks evaluate on 0-2,
  model selection used 300 and the realistic perception was calibrated on 100-104), perceived by the realistic simulated
  perception (its features live in the MiniLM text space, ``simulated-minilm``);
* real: consecutive 7-Scenes frames (``EMBODIEDSPLAT_DATA``), perceived by the embedded default
  perception ``conse`` (ConSE features in the same MiniLM space, ``conse-effnetlite0-minilm``).

No labels are read: the targets are the fused 2D features of the maps.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import ConfigError


def _perceived(perception, frames):
    out = []
    for f in frames:
        p = perception.process(f)
        if p.has_perception and p.embedding_space is None:
            p = p.with_perception(p.instance_ids, p.instance_features, perception.space)
        out.append(p)
    return out


def synthetic_frames(seed: int, n_frames: int, root: Path, text_encoder=None) -> tuple[list, object]:
    """Generate scene ``seed`` under ``root`` and perceive it (realistic mode) -> (frames, text encoder)."""
    from ..datasets import ScanNetDataset
    from ..synthetic import SceneSpec, generate_scene
    from ..synthetic.perception import Faults, SimulatedPerception

    g = generate_scene(Path(root) / f"train{seed}", SceneSpec(seed=seed, n_frames=n_frames))
    p = SimulatedPerception(g.root, Faults(), seed=seed, text_encoder=text_encoder, mode="realistic")
    return _perceived(p, ScanNetDataset(g.root)), p.text_encoder


def real_frames(n_frames: int, step: int, data_root: str | None = None, start: int = 0) -> list:
    """``n_frames`` 7-Scenes frames (every ``step``-th from ``start``) perceived by ``conse``."""
    from ..datasets import SevenScenesDataset
    from ..perception import create_perception

    root = data_root or os.environ.get("EMBODIEDSPLAT_DATA")
    if not root:
        raise ConfigError("real", "set EMBODIEDSPLAT_DATA (the folder holding 7scenes-redkitchen) or pass --real-data")
    scene = Path(root) / "7scenes-redkitchen"
    if not scene.is_dir():
        scene = Path(root)
    ds = SevenScenesDataset(scene)
    idx = list(range(start, len(ds), step))[:n_frames]
    return _perceived(create_perception("conse"), (ds[i] for i in idx))
