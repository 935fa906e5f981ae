"""How the 2D-3D ensemble treats Gaussians without 2D semantics, measured on TUNING seeds (not 0-2).

    python bench/full_ensemble_tuning.py dump SEED [--frames 40] [--perceptions realistic,oracle] [--out DIR]
    python bench/full_ensemble_tuning.py eval 'DIR/dump_realistic_*.pt'

``dump`` builds a full-variant map (shipped weights) of the synthetic scene SEED per perception, as
bench/semantic.py does, and saves its Gaussians, P2D [M, C], the 3D cosines [M, C], the no-2D mask and
the GT. ``eval`` re-annotates the GT points once per map (the Mahalanobis weights of
``annotate_points`` as a sparse [N, M] matrix: the cutoff and the support clipping of the
protocol, computed over every Gaussian instead of the ones with non-zero probabilities) and prints
the mIoU of: 2D, 3D, the eq. as it stands (no-2D Gaussians abstain, P2D = 0), the first version (no-2D
Gaussians answer with P3D) and P3D scaled by 1e-3 / 1e-1 there, per tau. Used for docs/full-variant.md
(seeds 300-302; evaluation seeds 0-2 were not used for this choice).
"""

from __future__ import annotations

import argparse
import glob
import inspect
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
import semantic as B  # noqa: E402

from embodiedsplat import MapConfig, OnlineMapper  # noqa: E402
from embodiedsplat.datasets import ScanNetDataset, read_labelled_ply  # noqa: E402
from embodiedsplat.evaluation import class_subset, prompts  # noqa: E402
from embodiedsplat.evaluation.metrics import confusion_matrix, segmentation_scores  # noqa: E402
from embodiedsplat.evaluation.protocol import gt_indices  # noqa: E402
from embodiedsplat.synthetic import SceneSpec, generate_scene  # noqa: E402

C = 19


def dump(seed: int, frames: int, perceptions: list[str], out: Path) -> None:
    torch.set_num_threads(1)
    holder: dict = {}
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        g = generate_scene(Path(tmp) / f"s{seed}", SceneSpec(seed=seed, n_frames=frames))
        gt = read_labelled_ply(g.gt_path)
        ids, names = class_subset(C)
        for p in perceptions:
            perception = B.make_perception(p, g.root, "cpu", holder)
            emb = perception.encode_text(prompts(names))
            m = OnlineMapper(MapConfig(semantic_weight_dtype="float16", variant="full"))
            for f in ScanNetDataset(g.root):
                o = perception.process(f)
                if o.has_perception and o.embedding_space is None:
                    o = o.with_perception(o.instance_ids, o.instance_features, perception.space)
                m.add_frame(o)
            gs = m.gaussians()
            d = dict(means=gs.means, quats=gs.quats, scales=gs.scales, opac=gs.opacities,
                     p2=m.field_2d.classify(emb, m.config.classify_temperature, True).half(),
                     cos3=m.field_3d.query(emb).half(), no2d=~(m.sparse.sem_w > 0).any(1),
                     pts=torch.from_numpy(gt.points), tgt=torch.from_numpy(gt_indices(gt.labels, ids)))
            torch.save(d, out / f"dump_{p}_{seed}.pt")
            print(seed, p, "M", len(m), f"no 2D {100 * float(d['no2d'].float().mean()):.1f}%", flush=True)


def _weights(d: dict):
    """The protocol's annotation weights as a sparse [N, M] matrix (N: evaluated GT points)."""
    import embodiedsplat.evaluation.annotate as A

    src = inspect.getsource(A.annotate_points)
    src = src.replace("out.index_add_(0, p_idx, w[:, None] * P[g])", "PAIRS.append((p_idx, live_idx[g], w))")
    src = src.replace("live = (opacities > 0) & (logits.abs().sum(1) > 0)",
                      "live = (opacities > 0) & (logits.abs().sum(1) > 0)\n    live_idx = torch.nonzero(live).squeeze(1)")
    pairs: list = []
    ns = dict(A.__dict__, PAIRS=pairs)
    exec(src, ns)  # noqa: S102 (this file's own transformation of the library function)
    sel = d["tgt"] >= 0
    M = d["means"].shape[0]
    ns["annotate_points"](d["pts"][sel].float(), d["means"], d["quats"], d["scales"], d["opac"], torch.ones(M, 1))
    p, g, w = (torch.cat([x[i] for x in pairs]) for i in range(3))
    warnings.filterwarnings("ignore", message="Sparse")  # torch: CSR is beta, invariant checks off
    W = torch.sparse_coo_tensor(torch.stack([p, g]), w, (int(sel.sum()), M)).coalesce().to_sparse_csr()
    return W, d["tgt"][sel].numpy()


def _miou(W, tgt, probs) -> float:
    lg = W @ probs.float()
    pred = torch.where(lg.sum(1) > 0, lg.argmax(1), -1).numpy()
    return segmentation_scores(confusion_matrix(pred, tgt, C), [str(i) for i in range(C)]).miou


def variants(d: dict, temperature: float = 100.0) -> dict:
    p2, no, p3 = d["p2"].float(), d["no2d"][:, None], torch.softmax(temperature * d["cos3"].float(), 1)
    out = {"2d": p2, "3d": p3}
    for tau in (0.5, 0.6, 0.7, 0.8, 0.9):
        e = torch.maximum(p2, p3).pow(tau) * torch.minimum(p2, p3).pow(1 - tau)  # = 0 where P2D = 0
        out[f"eq_t{tau}"] = e
        out[f"p3_where_no2d_t{tau}"] = torch.where(no, p3, e)
        out[f"1e-3p3_where_no2d_t{tau}"] = torch.where(no, 1e-3 * p3, e)
        out[f"1e-1p3_where_no2d_t{tau}"] = torch.where(no, 1e-1 * p3, e)
    return out


def evaluate(pattern: str) -> None:
    torch.set_num_threads(1)
    res: dict = {}
    files = sorted(glob.glob(pattern))
    for f in files:
        d = torch.load(f)
        W, tgt = _weights(d)
        for k, v in variants(d).items():
            res.setdefault(k, []).append(_miou(W, tgt, v))
    base = np.mean(res["2d"])
    print(f"{'variant':<24} {'mIoU':>6} {'vs 2d':>7}  per map ({', '.join(Path(f).stem for f in files)})")
    for k, v in res.items():
        print(f"{k:<24} {100 * np.mean(v):6.2f} {100 * (np.mean(v) - base):+7.2f}  " + " ".join(f"{100 * x:6.2f}" for x in v))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("dump")
    a.add_argument("seed", type=int)
    a.add_argument("--frames", type=int, default=40)
    a.add_argument("--perceptions", default="realistic,oracle")
    a.add_argument("--out", default="full-tuning")
    e = sub.add_parser("eval")
    e.add_argument("pattern")
    args = ap.parse_args(argv)
    if args.cmd == "dump":
        if args.seed in (0, 1, 2):
            ap.error("seeds 0-2 are the evaluation seeds: tune on others (300-302 here)")
        dump(args.seed, args.frames, args.perceptions.split(","), Path(args.out))
    else:
        evaluate(args.pattern)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
