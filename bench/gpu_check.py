"""One prepared check for a CUDA machine: the engine on ``device="cuda"``, CPU vs CUDA maps, the CUDA
tests and the query / fusion / render figures on CUDA, printed as one JSON.

Runs with the machine's own torch and the project on ``sys.path`` (nothing is installed):

    python bench/gpu_check.py [--json out.json] [--frames 300] [--M 3200000] [--budget-s 420]

1. frames: the 7-Scenes sample (``$EMBODIEDSPLAT_DATA/7scenes-redkitchen``), or a synthetic room when
   it is absent, with block instances and seeded random features as perception (so perception is
   excluded from every figure); decoded before anything is timed.
2. fusion: the same frames through a CPU map (backend "auto") and a CUDA map; keyframes/s of
   ``add_frame`` (CUDA synchronised), then the two maps compared order-independently (Gaussians
   matched by position, mutual nearest neighbours within 1e-4 m; fields compared on the matched
   pairs; the share of Gaussians without a partner reported): two devices round differently, so a
   near-tie may pair a local Gaussian with another global one, and index-by-index would shift.
3. query at ``--M`` x K=8.7K x D=768 (L=6, fused caches, ``_common.fused_field``): the kernel
   (eq. 7-8 on CUDA tensors), ``OnlineMapper.query`` on a new text each repeat, ``top_k(k=1000)``,
   ``classify`` with 20 classes, the dense O(MD) baseline; float32 and the compact map.
4. render 512x384 of 1M Gaussians: the torch back end, gsplat where installed, and the top-5 heatmap.
5. the CUDA tests: ``pytest -k cuda`` over tests/ (the tests that skip without a GPU).

Without CUDA it says so, runs the CPU parts at a small scale (the script itself is tested that
way) and skips the CUDA ones, each with its reason in the JSON. Sections that would pass the time
budget are skipped with a reason, so the whole run stays under 8 minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT / "src", ROOT / "server", ROOT / "client" / "src", ROOT / "bench"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

W, H = 512, 384


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timed(fn, device: str, repeats: int = 5, warmup: int = 1) -> dict:
    for _ in range(warmup):
        fn()
    _sync(device)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        runs.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": statistics.median(runs), "min_ms": min(runs), "runs": len(runs)}


# ----------------------------------------------------------------------------------------- frames
def load_frames(n: int, stride: int) -> tuple[list, str]:
    """(frames with perception attached, where they came from)."""
    from embodiedsplat.datasets import SevenScenesDataset, default_data_root

    root = default_data_root() / "7scenes-redkitchen"
    if root.is_dir():
        ds = SevenScenesDataset(root)
        out = []
        for i in range(0, min(n * stride, len(ds)), stride):
            f = ds[i]
            g = torch.Generator().manual_seed(i)
            ids = (torch.arange(f.height)[:, None] // 80) * 8 + torch.arange(f.width)[None, :] // 80
            out.append(f.with_perception(ids, torch.randn(int(ids.max()) + 1, 16, generator=g), "synthetic"))
        return out, str(root)
    from embodiedsplat import Frame, Intrinsics
    from embodiedsplat.synthetic import make_scene
    from embodiedsplat.synthetic.render import render_view
    from embodiedsplat.synthetic.trajectory import exploration_trajectory

    K = Intrinsics(240.0, 236.0, 159.5, 119.5)
    scene = make_scene(0)
    g = torch.Generator().manual_seed(0)
    out = []
    for pose in exploration_trajectory(scene.size, n, 0):
        r = render_view(scene, pose, K, 320, 240)
        ids = r.box.numpy()
        feats = torch.randn(int(ids.max()) + 1, 16, generator=g)
        out.append(Frame((r.rgb.numpy() * 255).astype(np.uint8), r.depth.numpy(), K, pose, instance_ids=ids,
                         instance_features=feats, embedding_space="synthetic"))
    return out, "synthetic room (7-Scenes sample absent)"


def run_map(frames, device: str):
    from embodiedsplat import MapConfig, OnlineMapper

    mapper = OnlineMapper(MapConfig(device=device))
    mapper.add_frame(frames[0])            # warm-up: JIT / CUDA context, not timed
    _sync(device)
    t0 = time.perf_counter()
    keys = 0
    for f in frames[1:]:
        keys += mapper.add_frame(f).keyframe
    _sync(device)
    wall = time.perf_counter() - t0
    return mapper, {"device": device, "gaussians": len(mapper), "keyframes": keys + 1, "frames": len(frames),
                    "keyframes_per_s": keys / wall if wall > 0 else None, "wall_s": wall}


def match_by_position(a: torch.Tensor, b: torch.Tensor, tol: float):
    """Mutual nearest neighbours of [Na, 3] / [Nb, 3] CPU points within ``tol``: (ia, ib) int64."""
    try:
        from scipy.spatial import cKDTree

        ta, tb = cKDTree(a.double().numpy()), cKDTree(b.double().numpy())
        d_ab, j_ab = tb.query(a.double().numpy(), distance_upper_bound=tol)
        _, j_ba = ta.query(b.double().numpy(), distance_upper_bound=tol)
        ia = np.nonzero(np.isfinite(d_ab))[0]
        ib = j_ab[ia]
        mutual = j_ba[ib] == ia
        return torch.from_numpy(ia[mutual]), torch.from_numpy(ib[mutual])
    except ImportError:  # no scipy on this box: chunked brute force on the GPU
        dev = "cuda" if torch.cuda.is_available() else "cpu"
        A, B = a.to(dev, torch.float64), b.to(dev, torch.float64)

        def nearest(x, y):
            best_d, best_j = [], []
            for s in range(0, len(x), 4096):
                d = torch.cdist(x[s:s + 4096], y)
                v, j = d.min(1)
                best_d.append(v)
                best_j.append(j)
            return torch.cat(best_d), torch.cat(best_j)

        d_ab, j_ab = nearest(A, B)
        _, j_ba = nearest(B, A)
        ia = torch.nonzero(d_ab <= tol).squeeze(1)
        ib = j_ab[ia]
        mutual = j_ba[ib] == ia
        return ia[mutual].cpu(), ib[mutual].cpu()


def compare_maps(cpu_map, cuda_map) -> dict:
    a, b = cpu_map.gaussians(), cuda_map.gaussians()
    to = {n: getattr(b, n).cpu() for n in ("means", "colors", "scales", "opacities", "confidence", "quats",
                                           "sem_idx", "sem_w", "codebook")}
    ia, ib = match_by_position(a.means, to["means"], 1e-4)
    unmatched = 1 - len(ia) / max(len(a), len(b), 1)
    out = {"cpu_gaussians": len(a), "cuda_gaussians": len(b), "unmatched_fraction": unmatched}
    for n in ("colors", "scales", "opacities", "confidence"):
        out[f"max_abs_diff_{n}"] = float((getattr(a, n)[ia] - to[n][ib]).abs().max()) if len(ia) else None
    out["min_abs_quat_dot"] = float((a.quats[ia] * to["quats"][ib]).sum(1).abs().min()) if len(ia) else None
    same = (a.sem_idx[ia] == to["sem_idx"][ib]).all(1)
    out["same_sem_idx_fraction"] = float(same.float().mean()) if len(ia) else None
    out["max_abs_diff_sem_w_same_idx"] = float((a.sem_w[ia][same].float() - to["sem_w"][ib][same].float()).abs().max()) \
        if bool(same.any()) else None
    out["max_abs_diff_codebook"] = float((a.codebook.float() - to["codebook"].float()).abs().max()) \
        if a.codebook.shape == to["codebook"].shape else None
    out["ok"] = bool(abs(len(a) - len(b)) <= max(2, len(b) // 500) and unmatched < 0.005
                     and out["same_sem_idx_fraction"] is not None and out["same_sem_idx_fraction"] > 0.99
                     and max(out[f"max_abs_diff_{n}"] for n in ("colors", "scales", "opacities", "confidence")) < 1e-3
                     and (out["max_abs_diff_codebook"] or 0) < 1e-5)
    return out


# ------------------------------------------------------------------------------------------ query
def query_figures(device: str, m: int, k: int, d: int, repeats: int) -> dict:
    from _common import fused_field, mapper_with_field
    from query import dense_omd

    from embodiedsplat import semantics

    codebook, idx, w, conf, _, _, obj_feat = fused_field(m, k, d, 6, seed=0)
    gen = torch.Generator().manual_seed(1)

    def text():
        t = obj_feat[int(torch.randint(0, len(obj_feat), (1,), generator=gen))] + 0.8 * torch.nn.functional.normalize(
            torch.randn(d, generator=gen), dim=0)
        return (t / t.norm()).to(device)

    res = {"device": device, "M": m, "K": k, "D": d, "L": 6}
    mapper = mapper_with_field(codebook, idx, w, conf, device=device)
    g = mapper.gaussians()
    t = text()
    res["kernel_ms"] = timed(lambda: semantics.codebook_similarity(g.sem_idx, g.sem_w, g.codebook, t), device,
                             repeats)["median_ms"]
    res["api_ms"] = timed(lambda: mapper.query(text()), device, repeats)["median_ms"]
    res["api_topk_ms"] = timed(lambda: mapper.top_k(text(), k=1000), device, repeats, warmup=2)["median_ms"]
    classes = torch.stack([text() for _ in range(20)])
    res["classify20_ms"] = timed(lambda: mapper.classify(classes), device, repeats)["median_ms"]
    rows = min(m, 262_144 if device == "cpu" else m)
    try:
        feats = torch.nn.functional.normalize(torch.randn((rows, d), device=device), dim=1)
        out = torch.empty(m, device=device)
        res["dense_omd_ms"] = timed(lambda: dense_omd(feats, text(), m, out), device, 3)["median_ms"]
        res["speedup_omd"] = res["dense_omd_ms"] / res["api_ms"]
        del feats, out
    except RuntimeError as exc:  # out of device memory  # pragma: no cover - device dependent
        res["dense_omd_ms"] = f"skipped: {exc}"
    del mapper, g
    from embodiedsplat import quantized

    compact = mapper_with_field(codebook, idx.to(torch.int16), quantized.quantize_weights(w), conf,
                                (w.sum(1) * conf).half(), weight_dtype="uint8", codebook_dtype="float16", device=device)
    res["api_ms_compact"] = timed(lambda: compact.query(text()), device, repeats)["median_ms"]
    res["classify20_ms_compact"] = timed(lambda: compact.classify(classes), device, repeats)["median_ms"]
    return res


# ----------------------------------------------------------------------------------------- render
def render_figures(device: str, frames, repeats: int, n: int = 1_000_000) -> dict:
    """Render timings of ``n`` pixel splats (bench/render.py's scene) at 512x384, top-5 heatmap included."""
    from render import pixel_splats, subsample

    from embodiedsplat.render import render

    scene = pixel_splats(frames[:: max(1, len(frames) // 16)][:16])
    if scene[0].shape[0] < n:
        scene = tuple(torch.cat([t] * (-(-n // t.shape[0]))) for t in scene)
    g = tuple(t.to(device) for t in subsample(scene, n))
    f = frames[len(frames) // 2]
    K = f.intrinsics.scaled(W / f.width, H / f.height)
    res = {"device": device, "gaussians": n, "width": W, "height": H}
    tag = "1m" if n == 1_000_000 else f"{n // 1000}k"
    backends = ["torch"] if device != "cpu" else ["numba"]
    try:
        import gsplat  # noqa: F401

        if device != "cpu":
            backends.append("gsplat")
    except ImportError:
        res["gsplat"] = "not installed"
    for b in backends:
        res[f"ms_{tag}_{b}"] = timed(lambda b=b: render(*g, f.pose, K, W, H, backend=b), device, repeats)["median_ms"]
    values = g[4][:, 0].contiguous()
    b = backends[0]
    res[f"heatmap_ms_{tag}_{b}"] = timed(lambda: render(*g, f.pose, K, W, H, gaussian_values=values, backend=b), device,
                                      repeats)["median_ms"]
    return res


def cuda_tests(timeout_s: int) -> dict:
    cmd = [sys.executable, "-m", "pytest", "-q", "-k", "cuda", "-p", "no:cacheprovider", str(ROOT / "tests")]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(str(ROOT / p) for p in ("src", "server", "client/src")))
    try:
        r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"ok": False, "summary": f"timed out after {timeout_s} s"}
    lines = [x for x in (r.stdout + r.stderr).strip().splitlines() if x.strip()]
    return {"ok": r.returncode in (0, 5), "returncode": r.returncode, "summary": lines[-1] if lines else "",
            "tail": lines[-15:]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=None, help="frames streamed (default 300 on CUDA, 40 on CPU)")
    ap.add_argument("--stride", type=int, default=3, help="every N-th 7-Scenes frame")
    ap.add_argument("--M", type=int, default=None, help="Gaussians of the query map (3.2M on CUDA, 200k on CPU)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--budget-s", type=float, default=420.0, help="sections that would start after this are skipped")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    start = time.perf_counter()
    cuda = torch.cuda.is_available()
    device = "cuda" if cuda else "cpu"
    res: dict = {"torch": torch.__version__, "torch_cuda": torch.version.cuda, "cuda_available": cuda,
                 "gpu": torch.cuda.get_device_name(0) if cuda else None, "python": sys.version.split()[0]}
    for mod in ("numba", "scipy", "gsplat"):
        try:
            res[mod] = __import__(mod).__version__
        except ImportError:
            res[mod] = None
    try:
        import embodiedsplat  # noqa: F401  (numba is a hard dependency of the engine)
    except ImportError as exc:
        res["error"] = f"the engine does not import here: {exc} (install its dependencies: numpy, numba, pillow)"
        print(json.dumps(res, indent=2))
        raise SystemExit(1) from None
    if not cuda:
        res["note"] = ("no CUDA device: the CUDA map, the CPU-vs-CUDA comparison and the CUDA tests are skipped; "
                       "the CPU parts ran at a small scale to check the script")
    frames_n = args.frames or (300 if cuda else 40)
    m = args.M or (3_200_000 if cuda else 200_000)

    def left() -> float:
        return args.budget_s - (time.perf_counter() - start)

    sections = {}
    frames, source = load_frames(frames_n, args.stride)
    res["frames_source"] = source
    try:
        cpu_map, sections["fusion_cpu"] = run_map(frames, "cpu")
        if cuda:
            cuda_map, sections["fusion_cuda"] = run_map(frames, "cuda")
            sections["cpu_vs_cuda_map"] = compare_maps(cpu_map, cuda_map)
            del cuda_map
        else:
            sections["fusion_cuda"] = sections["cpu_vs_cuda_map"] = "skipped: no CUDA device"
        del cpu_map
    except Exception as exc:  # report and go on: one JSON whatever fails
        sections["fusion_error"] = f"{type(exc).__name__}: {exc}"
    for name, fn in (("query", lambda: query_figures(device, m, 8_700, 768, args.repeats)),
                     ("render", lambda: render_figures(device, frames, args.repeats,
                                                       1_000_000 if cuda else 100_000))):
        if left() < 60:
            sections[name] = f"skipped: {left():.0f} s of the {args.budget_s:.0f} s budget left"
            continue
        try:
            sections[name] = fn()
        except Exception as exc:
            sections[name] = f"error: {type(exc).__name__}: {exc}"
        if cuda:
            torch.cuda.empty_cache()
    if cuda:
        sections["cuda_tests"] = cuda_tests(int(max(60, min(240, left() + 60))))
    else:
        sections["cuda_tests"] = "skipped: no CUDA device (the CUDA tests skip themselves on CPU)"
    res.update(sections)
    res["wall_s"] = time.perf_counter() - start
    text = json.dumps(res, indent=2, default=str)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return res


if __name__ == "__main__":
    main()
