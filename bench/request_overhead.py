"""CPU of the parts of a REST /query outside the scoring pass, each in isolation (one thread, best of 3).

    python bench/request_overhead.py [--map F] [--json F]
    python bench/request_overhead.py --server [--rounds 3] [--json F]

- ``boxes_ms``: ``boxes_of_points`` (3 boxes) on a query's box candidates: the best 5,000 points of 32
  queries on the realistic map (``--map``: bench/realistic_search.py's cached map; built there if absent,
  ~1 min), or synthetic blobs without it. An older tree's figure: ``PYTHONPATH=OLD/src python bench/...``.
- ``thread_hop_us``: the event loop handing a request to a thread and back, 16 at once: starlette's
  ``run_in_threadpool`` (anyio's worker queue, the route before session 10) vs ``loop.run_in_executor`` on a
  ``ThreadPoolExecutor`` (the route now), on asyncio's loop and, when installed, uvloop's.
- ``json_us``: a 10-hit, 3-box answer written by ``JSONResponse`` (json.dumps) vs orjson (when installed);
  ``top_list_us``: the answer's ``top`` list from the gathered rows (per-element numpy scalars vs ``tolist``).
- ``route_us``: a POST through a FastAPI app (no network), to an endpoint shaped as /query's (a path parameter,
  the ``Request``, the API-key ``Header`` dependency) vs the same endpoint as a plain starlette ``Route``
  ahead of it (the route now), vs a bare ASGI callable (the floor).

``--server`` instead: the whole request path, ``server_cpu_ms_per_query`` of a server process
(bench/service.py's ``ServerProcess`` and ``run_queries``) on a small map (one far-apart 640x480 keyframe,
76,800 Gaussians, so scoring is a small part), 16 closed-loop clients x 40 queries of the realistic row's
shape (512 floats, ``top_k`` 10, 3 boxes), no stream, ``--rounds`` times on one server. To compare trees,
alternate ``PYTHONPATH=TREE/src:TREE/server:TREE/client/src python bench/request_overhead.py --server``.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures as cf
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def best_us(f, n: int, reps: int = 3) -> float:
    """CPU microseconds per call of ``f`` (n calls, best of ``reps``)."""
    out = []
    for _ in range(reps):
        t = time.process_time()
        for _ in range(n):
            f()
        out.append((time.process_time() - t) / n * 1e6)
    return round(min(out), 2)


def box_inputs(map_path: Path) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(xyz [32, 5000, 3] float32, scores [32, 5000] float32, candidate counts) of 32 queries."""
    import torch

    from embodiedsplat.search import candidate_count, search

    rng = np.random.default_rng(1)
    if map_path.exists():
        import types

        d = torch.load(map_path)
        g = types.SimpleNamespace(features=None, sem_idx=d["sem_idx"], sem_w=d["sem_w"], codebook=d["codebook"],
                                  means=d["means"])
        feats = d["features"].numpy()
        pick = feats[rng.integers(0, len(feats), 32)]
        emb = torch.from_numpy((pick + 0.5 * rng.standard_normal(pick.shape) / np.sqrt(pick.shape[1])).astype(np.float32))
        r = search(g, emb, 5000, workers=1)
        return r.xyz.numpy(), r.scores.numpy(), [candidate_count(int(n)) for n in r.n_pos]
    xyz = np.stack([np.concatenate([c + rng.normal(0, 0.15, (500, 3)) for c in rng.uniform(0, 40, (10, 3))])
                    for _ in range(32)]).astype(np.float32)
    return xyz, np.sort(rng.random((32, 5000)).astype(np.float32))[:, ::-1].copy(), [5000] * 32


def thread_hops(loop_factory, kind: str, n: int = 8000, concurrent: int = 16) -> float:
    from starlette.concurrency import run_in_threadpool

    def work():
        return 1

    async def main() -> float:
        loop = asyncio.get_running_loop()
        pool = cf.ThreadPoolExecutor(40)

        async def client(k: int):
            for _ in range(k):
                await (run_in_threadpool(work) if kind == "anyio" else loop.run_in_executor(pool, work))

        await asyncio.gather(*[client(50) for _ in range(concurrent)])   # threads started
        t = time.process_time()
        await asyncio.gather(*[client(n // concurrent) for _ in range(concurrent)])
        spent = (time.process_time() - t) / n * 1e6
        pool.shutdown()
        return spent

    with asyncio.Runner(loop_factory=loop_factory) as runner:
        return round(min(runner.run(main()) for _ in range(3)), 1)


def route_costs(n: int = 3000) -> dict:
    from typing import Annotated

    from fastapi import Depends, FastAPI, Header, Request
    from fastapi.responses import Response
    from starlette.routing import Route

    app = FastAPI()

    async def api_key(authorization: Annotated[str | None, Header()] = None) -> str | None:
        return None

    @app.post("/fastapi/{sid}/query")
    async def documented(sid: str, request: Request, key: Annotated[str | None, Depends(api_key)]) -> Response:
        await request.body()
        return Response(b"{}", media_type="application/json")

    async def plain(request: Request) -> Response:
        return await documented(request.path_params["sid"], request, await api_key(request.headers.get("authorization")))

    app.router.routes.insert(0, Route("/plain/{sid}/query", plain, methods=["POST"]))

    async def bare(scope, receive, send):
        await receive()
        await send({"type": "http.response.start", "status": 200, "headers": [(b"content-type", b"application/json")]})
        await send({"type": "http.response.body", "body": b"{}"})

    body = b"x" * 6000   # a 512-float embedding's JSON

    async def receive():
        return {"type": "http.request", "body": body, "more_body": False}

    async def send(message):
        pass

    async def cost(target, path: str) -> float:
        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
                 "path": path, "raw_path": path.encode(), "root_path": "", "query_string": b"", "client": ("127.0.0.1", 1),
                 "server": ("127.0.0.1", 2), "headers": [(b"content-type", b"application/json"), (b"content-length", b"6000")]}
        for _ in range(200):
            await target(dict(scope), receive, send)
        t = time.process_time()
        for _ in range(n):
            await target(dict(scope), receive, send)
        return round((time.process_time() - t) / n * 1e6, 1)

    return {name: min(asyncio.run(cost(target, path)) for _ in range(3)) for name, target, path in (
        ("FastAPI route + Header dependency", app, "/fastapi/s1/query"), ("starlette Route", app, "/plain/s1/query"),
        ("bare ASGI", bare, "/"))}


def server_rows(rounds: int) -> dict:
    sys.path.insert(0, str(Path(__file__).parent))
    import service as sb
    from embodiedsplat_client import Client

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp, sb._server(tmp, False, device="cpu") as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session()
        s.stream(sb.big_map_frames(70_000, 512, rng), max_in_flight=4)
        q = rng.standard_normal((16 * 40, 512)).astype(np.float32)
        bodies = [json.dumps({"embedding": e.tolist(), "top_k": 10, "boxes": 3}).encode() for e in q]
        for e in q[:4]:
            s.query(embedding=e.tolist())
        sb.run_queries(svc, s.id, bodies, 16, 10)                               # warm
        res = [sb.run_queries(svc, s.id, bodies, 16, 40) for _ in range(rounds)]
        return {"gaussians": s.stats()["num_gaussians"], "loadavg_1min": round(os.getloadavg()[0], 2),
                "server_cpu_ms_per_query": [r["cpu_ms_per_request"]["server"] for r in res],
                "p50_ms": [round(r["p50_ms"], 1) for r in res], "queries_per_s": [r["throughput_per_s"] for r in res]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", type=Path, default=Path(tempfile.gettempdir()) / "embodiedsplat-realistic-map.pt")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--server", action="store_true", help="server CPU per query on a small map (see the doc)")
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args(argv)
    if args.server:
        import embodiedsplat_server

        out = {"server": str(Path(embodiedsplat_server.__file__).parents[1])} | server_rows(args.rounds)
        print(json.dumps(out))
        if args.json:
            args.json.write_text(json.dumps(out, indent=1))
        return 0
    if not args.map.exists():
        sys.path.insert(0, str(Path(__file__).parent))
        from realistic_search import build_map

        build_map(args.map)
    from embodiedsplat.search import boxes_of_points

    xyz, vals, ks = box_inputs(args.map)
    out: dict = {"engine": str(Path(sys.modules["embodiedsplat"].__file__).parents[1]),
                 "loadavg_1min": round(os.getloadavg()[0], 2), "box_points": ks[:4]}
    boxes_of_points(xyz[0, :ks[0]], vals[0, :ks[0]], 3)                      # compile / load
    q = iter(range(10**9))
    out["boxes_ms"] = round(best_us(lambda: (c := next(q) % 32, boxes_of_points(xyz[c, :ks[c]], vals[c, :ks[c]], 3)),
                                    320) / 1e3, 4)
    loops = {"asyncio": asyncio.new_event_loop}
    try:
        import uvloop

        loops["uvloop"] = uvloop.new_event_loop
    except ImportError:
        pass
    out["thread_hop_us"] = {f"{name} {kind}": thread_hops(f, kind) for name, f in loops.items()
                            for kind in ("anyio", "executor")}
    from starlette.responses import JSONResponse

    rows = np.arange(10, dtype=np.int64) * 7919
    top = [{"index": i, "xyz": [round(c, 5) for c in pt], "score": v}
           for i, pt, v in zip(rows.tolist(), xyz[0, :10].tolist(), vals[0, :10].tolist(), strict=True)]
    answer = {"session_id": "s" * 12, "num_gaussians": 1_387_340, "query_ms": 91.234567,
              "queries": [{"text": None, "top": top, "boxes": boxes_of_points(xyz[0], vals[0], 3),
                           "max_score": float(vals[0, 0])}],
              "timings_ms": {"parse": 0.07, "embed": 0.07, "batch_wait": 28.1, "score_select": 49.6, "answer": 0.6}}
    out["answer_bytes"] = len(JSONResponse(answer).body)
    out["json_us"] = {"JSONResponse": best_us(lambda: JSONResponse(answer), 3000)}
    try:
        import orjson

        out["json_us"]["orjson"] = best_us(lambda: orjson.dumps(answer), 3000)
        out["json_same_values"] = json.loads(orjson.dumps(answer)) == json.loads(JSONResponse(answer).body)
    except ImportError:
        pass
    x, v = xyz[0, :10], vals[0, :10]
    out["top_list_us"] = {
        "numpy scalars": best_us(lambda: [{"index": int(i), "xyz": [round(float(c), 5) for c in pt], "score": float(s)}
                                          for i, pt, s in zip(rows.tolist(), x, v.tolist(), strict=True)], 3000),
        "tolist": best_us(lambda: [{"index": i, "xyz": [round(c, 5) for c in pt], "score": s}
                                   for i, pt, s in zip(rows.tolist(), x.tolist(), v.tolist(), strict=True)], 3000)}
    out["route_us"] = route_costs()
    print(json.dumps(out))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
