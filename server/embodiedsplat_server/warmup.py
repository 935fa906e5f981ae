"""Warm-up before ``/readyz``: every request path once, on a small synthetic map nobody sees.

The first call of a numba kernel for an argument-type signature compiles it (seconds: a first query
took 13.5 s, a first render 8.8 s, then 17-27 ms and 0.3-0.9 s) or loads it from the kernel cache
(:mod:`.kernel_cache`); torch, the perception model and the PNG encoder have first-call costs too.
:func:`warm_up` pays them at start: a throwaway :class:`~.sessions.SessionManager` with the service's
mapper factory and perception (its own scratch directory, no metrics, no API keys, never on a
socket) takes a few synthetic RGB-D frames through the gRPC frame decoder and the session worker,
the stereo of colour-only streams runs once on a small synthetic pair, then the REST app answers
queries (one and several texts or vectors, enough of them for the entry index), a segmentation and
renders in every mode, plus the exports. The service's own sessions, metrics and session limit are
untouched.

The map has more than ``2 * SAMPLE_ROWS`` Gaussians so that the sampled-threshold and entry-index
query paths run too, not only the small-map one.
"""

from __future__ import annotations

import functools
import io
import logging
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from embodiedsplat.depth.mvs import warm_up_kernels

from .codec import decode_frame
from .kernel_cache import compiled_signatures
from .sessions import FrameResult, FrameStatus, SessionManager
from .settings import Settings

log = logging.getLogger("embodiedsplat.server")

SESSION_ID = "warm-up"
WIDTH, HEIGHT = 384, 256          # 192 x 128 Gaussians per keyframe at the default stride 2
FRAMES = 4                        # three walls (~70k Gaussians, above the query sample threshold 32768),
                                  # then the first wall again (fusion)
FEATURE_DIM = 16                  # supplied perception (servers without a perception backend)
SPACE = "warm-up"
_FX = _FY = 300.0


@dataclass
class WarmupReport:
    """What the warm-up did: seconds per step and the kernels it compiled or loaded."""

    seconds: dict[str, float] = field(default_factory=dict)
    kernels: dict[str, int] = field(default_factory=dict)    # {"module.function": signatures}
    num_gaussians: int = 0

    @property
    def total_s(self) -> float:
        return sum(self.seconds.values())


def wall_pose(i: int) -> np.ndarray:
    """[4, 4] float64 camera-to-world of frame ``i``: frames 0-2 turn 90 degrees about the vertical (y)
    axis each and move 0.2 m sideways, so each is a keyframe that sees a wall of its own; the last
    frame looks at the first wall again from 0.15 m closer, so its Gaussians fuse with the map's."""
    if i == FRAMES - 1:
        pose = wall_pose(0)
        pose[2, 3] = 0.15
        return pose
    a = np.pi / 2 * i
    c, s = np.cos(a), np.sin(a)
    pose = np.eye(4)
    pose[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    pose[:3, 3] = [0.2 * i, 0.0, 0.0]
    return pose


def synthetic_frames(with_perception: bool, seed: int = 0):
    """Encoded wire frames (``pb.Frame``) of a textured wall at 1.6-2.4 m: JPEG or raw RGB8 colour, 16-bit
    PNG depth in mm (the decoder's PNG and millimetre paths), and, ``with_perception``, supplied
    instances (image quadrants) with random unit features."""
    from PIL import Image

    from embodiedsplat_client.wire import encode_frame

    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    frames = []
    for i in range(FRAMES):
        depth_m = 2.0 + 0.4 * np.sin(u / 37.0 + i) * np.cos(v / 29.0) + 0.05 * rng.standard_normal((HEIGHT, WIDTH))
        depth_mm = np.clip(np.rint(depth_m * 1000), 1, 65534).astype(np.uint16)   # [H, W] uint16 mm
        depth_mm[:4, :4] = 0                                                       # a hole, as sensors have
        buf = io.BytesIO()
        Image.fromarray(depth_mm).save(buf, format="PNG")
        color = (rng.random((HEIGHT, WIDTH, 3)) * 80 + np.stack([u, v, u + v], -1) % 176).astype(np.uint8)
        if i % 2 == 0:  # JPEG as most clients send (the 7-Scenes reader too), raw RGB8 for the others
            jpeg = io.BytesIO()
            Image.fromarray(color).save(jpeg, format="JPEG", quality=90)
            color = jpeg.getvalue()
        extra = {}
        if with_perception:
            ids = (u >= WIDTH // 2).astype(np.int32) + 2 * (v >= HEIGHT // 2).astype(np.int32)  # [H, W] 4 quadrants
            feats = rng.standard_normal((4, FEATURE_DIM)).astype(np.float32)
            feats /= np.linalg.norm(feats, axis=1, keepdims=True)
            extra = {"instance_ids": ids, "instance_features": feats, "embedding_space": SPACE}
        frames.append(encode_frame(pose=wall_pose(i), intrinsics=(_FX, _FY, WIDTH / 2, HEIGHT / 2), color=color,
                                   depth=buf.getvalue(), depth_scale=1000.0, seq=i, session_id=SESSION_ID,
                                   timestamp=float(i), **extra))
    return frames


def _ingest(manager: SessionManager, frames) -> list[FrameResult]:
    """The frames through the session's decoder and worker, as the gRPC layer hands them over."""
    session = manager.create(SESSION_ID, "warm-up")
    results: list[FrameResult] = []
    done = threading.Event()

    def ack(result: FrameResult) -> None:
        results.append(result)
        if len(results) == len(frames):
            done.set()

    for msg in frames:
        session.accept(msg.seq, functools.partial(decode_frame, msg, manager.settings.max_image_pixels), ack)
    if not done.wait(600):
        raise RuntimeError("warm-up: the session worker did not process its frames in 600 s")
    bad = [r for r in results if r.status is FrameStatus.REJECTED]
    if bad:
        raise RuntimeError(f"warm-up: frame {bad[0].seq} rejected: {bad[0].field}: {bad[0].error}")
    return results


def _requests(client, text: bool, dim: int) -> dict[str, float]:
    """The REST paths a client uses, each checked for a 2xx answer; seconds per group."""
    rng = np.random.default_rng(1)
    base = f"/v1/sessions/{SESSION_ID}"

    def vectors(n: int) -> list[list[float]]:
        v = rng.standard_normal((n, dim)).astype(np.float32)
        return (v / np.linalg.norm(v, axis=1, keepdims=True)).tolist()

    def post(path: str, body: dict, **headers):
        r = client.post(base + path, json=body, headers=headers)
        if r.status_code >= 300:
            raise RuntimeError(f"warm-up: POST {path} answered {r.status_code}: {r.text[:300]}")
        return r

    one = {"text": "a chair"} if text else {"embedding": vectors(1)[0]}
    many = {"texts": ["a chair", "a table", "a lamp"]} if text else {"embedding": vectors(3)}
    classes = {"classes": ["chair", "table", "lamp"]} if text else {"embeddings": vectors(3)}
    heat = {"text": "a chair"} if text else {"embedding": vectors(1)[0]}
    pose = wall_pose(0).tolist()
    view = {"pose": pose, "intrinsics": {"fx": _FX / 4, "fy": _FY / 4, "cx": WIDTH / 8, "cy": HEIGHT / 8},
            "width": WIDTH // 4, "height": HEIGHT // 4}
    seconds = {}
    t = time.perf_counter()
    # the same map revision several times: the batcher builds its entry index at the second batch and
    # uses it from then on (both paths compile); one and several columns; with and without boxes
    for body in (one, one, many, one | {"top_k": 100, "boxes": 0}, many | {"top_k": 1}):
        post("/query", body)
    seconds["query"] = time.perf_counter() - t
    t = time.perf_counter()
    post("/segment", classes)
    post("/segment", classes | {"labels": True}, accept="application/vnd.msgpack")
    seconds["segment"] = time.perf_counter() - t
    t = time.perf_counter()
    post("/render", view | {"mode": "rgb"})
    post("/render", view | {"mode": "depth"}, accept="application/x-npy")
    post("/render", view | {"mode": "heatmap"} | heat)
    post("/render", view | {"mode": "labels"} | classes)
    seconds["render"] = time.perf_counter() - t
    t = time.perf_counter()
    for fmt in ("ply", "splat"):
        r = client.get(base + "/export", params={"format": fmt})
        if r.status_code != 200:
            raise RuntimeError(f"warm-up: GET /export?format={fmt} answered {r.status_code}: {r.text[:300]}")
    seconds["export"] = time.perf_counter() - t
    return seconds


def _entry_rule_labels(mapper, dim: int) -> None:
    """Labels under the official classify rule (``MapConfig.classify_rule="entry-softmax"``, a session
    option): its fused label argmax is a kernel the default rule's /segment never reaches; the default
    rule at every class-group width up to ``kernels.COSINE_MAX_QUERIES``; and the search's fused select at
    every column-group width up to ``kernels.SELECT_REGISTER_COLUMNS_MAX``."""
    gaussians = getattr(mapper, "gaussians", None)
    if gaussians is None:
        return
    import torch

    from embodiedsplat import kernels, semantics

    v = gaussians()
    if v.codebook.shape[0] == 0:
        return
    classes = torch.randn(3, dim, generator=torch.Generator().manual_seed(2))
    semantics.classify(v.sem_idx, v.sem_w, v.codebook, classes.to(v.codebook.device), rule="entry-softmax")
    # The default rule's kernel is compiled per group of 8 classes (kernels._softmax_blocks: a row's
    # scores in 8-column vectors): /segment above ran one group; a 20-class segmentation needs 3. Each
    # width once, so no first request after ready compiles (about 1.5 s each when not in the kernel cache).
    for q in range(16, kernels.COSINE_MAX_QUERIES + 1, 8):
        classes = torch.randn(q, dim, generator=torch.Generator().manual_seed(q))
        semantics.classify(v.sem_idx, v.sem_w, v.codebook, classes.to(v.codebook.device), rule="feature-softmax")
    # A map whose class table outgrows 256 KiB (20 classes: K > 3,276 entries) scores on an int16 copy of
    # it (kernels._nb_softmax_rows_int16): the throwaway map is too small to reach it, so each width once.
    if v.sem_idx.device.type == "cpu":
        for q in range(8, kernels.COSINE_MAX_QUERIES + 1, 8):
            table = torch.randn(v.codebook.shape[0], q, generator=torch.Generator().manual_seed(q))
            kernels.sparse_softmax_max(v.sem_idx[:64], v.sem_w[:64], table, 100.0, quantize=True)
    # The search's fused select keeps its rows in registers per group of 8 columns (kernels._select_block), up to
    # 32: /query above ran one group; a batch of 9-32 query vectors needs 2-4 (seconds each to compile).
    if v.sem_idx.device.type == "cpu":
        for q in range(9, kernels.SELECT_REGISTER_COLUMNS_MAX + 1, 8):
            table = torch.zeros(v.codebook.shape[0], q)
            kernels.sparse_weighted_sum_select(v.sem_idx[:64], v.sem_w[:64], table, torch.full((q,), 1.0))


def warm_up(settings: Settings, mapper_factory, perception=None) -> WarmupReport:
    """Run every request path once on a throwaway map (see the module doc); raises RuntimeError naming
    the step that failed. ``mapper_factory`` and ``perception`` are the service's own."""
    from fastapi.testclient import TestClient

    from .rest import create_app

    report = WarmupReport()
    before = compiled_signatures()
    with tempfile.TemporaryDirectory(prefix="embodiedsplat-warmup-") as scratch:
        # the service's limits and map settings; its own directory, one session, no keys, no restore
        # (and room for its own frames and views, whatever the service's caps are)
        s = settings.model_copy(update={
            "data_dir": Path(scratch), "max_sessions": 1, "restore": False, "snapshot_on_shutdown": False,
            "api_keys": [], "session_memory_mb": 0.0, "cors_origins": [],
            "query_index_after_s": 0.0,   # the throwaway map is young: its queries must take the index path too
            "max_image_pixels": max(settings.max_image_pixels, WIDTH * HEIGHT),
            "max_render_pixels": max(settings.max_render_pixels, WIDTH * HEIGHT // 16)})
        manager = SessionManager(s, mapper_factory, perception, metrics=None)
        try:
            t = time.perf_counter()
            frames = synthetic_frames(with_perception=perception is None)
            _ingest(manager, frames)
            report.seconds["ingest"] = time.perf_counter() - t
            t = time.perf_counter()
            warm_up_kernels()   # the colour-only (mvs) path's kernels: RGB-D frames above never run them
            report.seconds["stereo"] = time.perf_counter() - t
            session = manager.get(SESSION_ID)
            report.num_gaussians = session.num_gaussians
            dim = getattr(session.mapper, "feature_dim", None)   # (a custom mapper may not say)
            if dim:  # a map without semantics (a mapper that keeps none) has nothing to query
                quiet = [logging.getLogger(n) for n in ("httpx", "httpx2")]  # no request log lines for these
                levels = [q.level for q in quiet]
                for q in quiet:
                    q.setLevel(max(q.getEffectiveLevel(), logging.WARNING))
                try:
                    with TestClient(create_app(manager), raise_server_exceptions=True) as client:
                        report.seconds |= _requests(client, text=perception is not None, dim=int(dim))
                    _entry_rule_labels(session.mapper, int(dim))
                finally:
                    for q, level in zip(quiet, levels, strict=True):
                        q.setLevel(level)
        finally:
            manager.shutdown()
    after = compiled_signatures()
    report.kernels = {name: n - before.get(name, 0) for name, n in after.items() if n > before.get(name, 0)}
    return report
