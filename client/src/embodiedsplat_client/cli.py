"""``embodiedsplat-client``: stream a dataset folder, query, segment and export over the service."""

from __future__ import annotations

import argparse
import json
import os
import sys

import grpc

from .client import Client, ServiceError
from .datasets import dataset_length, iter_dataset



def _window(text: str) -> int:
    n = int(text)
    if not 1 <= n <= 4096:
        raise argparse.ArgumentTypeError(f"got {n}, expected 1 to 4096")
    return n

def _setting(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"got {text!r}, expected NAME=VALUE (e.g. codebook_dtype=int11)")
    return name.strip(), value.strip()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="embodiedsplat-client", description=__doc__)
    p.add_argument("--grpc", default=os.environ.get("EMBODIEDSPLAT_GRPC", "localhost:50051"), help="HOST:PORT")
    p.add_argument("--http", default=os.environ.get("EMBODIEDSPLAT_HTTP", "http://localhost:8080"), help="URL")
    p.add_argument("--api-key", default=os.environ.get("EMBODIEDSPLAT_API_KEY"))
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser(
        "stream", help="stream a 7-Scenes or ScanNet-export folder; prints the session id",
        description="Prints the session id alone on stdout (ID=$(embodiedsplat-client stream DIR) works); the "
        "progress bar, rejected frames and the final session stats go to stderr. With --json a second stdout "
        "line holds the stats as one JSON object (the fields of `embodiedsplat-client stats`).",
    )
    s.add_argument("dataset_dir")
    s.add_argument("--session", default=None, help="existing session id (default: create one)")
    s.add_argument("--limit", type=int, default=None)
    s.add_argument("--start", type=int, default=0)
    s.add_argument("--resume", action="store_true",
                   help="with --session: send only the frames after the server's last applied, durable seq")
    s.add_argument("--no-depth", action="store_true",
                   help="send colour and poses only; a new session then estimates depth by multi-view stereo "
                   "(depth source mvs)")
    s.add_argument("--depth-source", default=None, choices=["auto", "sensor", "mvs", "completion", "supplied"],
                   help="depth source of a new session (default: the server's; mvs with --no-depth)")
    s.add_argument("--map-config", type=_setting, action="append", default=[], metavar="NAME=VALUE",
                   help="semantic storage layout of a new session, overriding the server's (repeatable): "
                   "codebook_dtype=float32|float16|int8..int12, semantic_weight_dtype=float32|float16|uint8; "
                   "codebook_dtype=int11 with semantic_weight_dtype=uint8 is the compact layout")
    s.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"), default=None,
                   help="send these intrinsics instead of the dataset's (e.g. the colour camera's for "
                   "--no-depth: 7-Scenes colour is ~525 px, its depth 585 px)")
    s.add_argument("--no-progress", action="store_true")
    s.add_argument("--max-in-flight", type=_window, default=64, metavar="N",
                   help="frames sent and not acknowledged yet (1-4096, default 64). Under --fsync batch an ack "
                   "waits for its fsync: a fast stream needs frames/s x (queue + fsync) seconds of frames in flight")
    s.add_argument("--json", action="store_true", help="print the session stats as one JSON line on stdout after the id")
    q = sub.add_parser("query", help="best-matching Gaussians and boxes for a text")
    q.add_argument("session_id")
    q.add_argument("text")
    q.add_argument("--top-k", type=int, default=10)
    g = sub.add_parser("segment", help="per-class Gaussian counts")
    g.add_argument("session_id")
    g.add_argument("classes", nargs="+")
    e = sub.add_parser("export", help="download the map as a 3DGS PLY (or --format splat / zip)")
    e.add_argument("session_id")
    e.add_argument("path")
    e.add_argument("--format", default="ply", choices=["ply", "splat", "zip"],
                   help="ply: plain INRIA 3DGS PLY; splat: 32-byte records (web viewers); zip: PLY with "
                   "semantics + codebook.npy + meta.json")
    e.add_argument("--semantics", action="store_true", help="ply: add confidence, sem_idx_*, sem_w_* properties")
    r = sub.add_parser("render", help="render a view of the map to a PNG (or .npy with --raw)")
    r.add_argument("session_id")
    r.add_argument("path", help="output file (PNG; .npy with --raw)")
    r.add_argument("--mode", default="rgb", choices=["rgb", "depth", "heatmap", "labels"])
    src = r.add_mutually_exclusive_group(required=True)
    src.add_argument("--pose-file", help="4x4 camera-to-world as text (7-Scenes / ScanNet pose .txt)")
    src.add_argument("--pose", type=float, nargs=16, metavar="V", help="16 numbers, row-major camera-to-world")
    r.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                   default=[585.0, 585.0, 320.0, 240.0], help="pixels (default: 7-Scenes 640x480)")
    r.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), default=[640, 480])
    r.add_argument("--text", help="heatmap: query text")
    r.add_argument("--classes", nargs="+", help="labels: class names (label i + 1 = class i, 0 = none)")
    r.add_argument("--score-range", type=float, nargs=2, metavar=("LO", "HI"), help="heatmap colour scale")
    r.add_argument("--raw", action="store_true", help="save the raw array as .npy instead of a PNG")
    i = sub.add_parser("stats", help="session statistics")
    i.add_argument("session_id")
    sub.add_parser("list", help="list sessions")
    return p


def _adapt(frames, no_depth: bool, intrinsics):
    """The dataset's frames without their depth and / or with other intrinsics."""
    for msg in frames:
        if no_depth:
            msg.ClearField("depth")
        if intrinsics:
            fx, fy, cx, cy = intrinsics
            msg.intrinsics.fx, msg.intrinsics.fy, msg.intrinsics.cx, msg.intrinsics.cy = fx, fy, cx, cy
        yield msg


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    client = Client(args.grpc, args.http, api_key=args.api_key)
    try:
        if args.command == "stream":
            if args.resume and not args.session:
                print("error: --resume needs --session ID", file=sys.stderr)
                return 2
            depth_source = args.depth_source or ("mvs" if args.no_depth else "")
            if args.session and args.map_config:
                print("error: --map-config is for a new session (without --session)", file=sys.stderr)
                return 2
            session = client.session(args.session) if args.session else client.create_session(
                depth_source=depth_source, map_config=dict(args.map_config))
            print(session.id, flush=True)
            total = dataset_length(args.dataset_dir) - args.start
            total = min(total, args.limit) if args.limit is not None else total
            frames = iter_dataset(args.dataset_dir, limit=args.limit, start=args.start)
            if args.no_depth or args.intrinsics:
                frames = _adapt(frames, args.no_depth, args.intrinsics)
            # an existing session resumes after what the server has applied and made durable
            result = session.stream(frames, progress=not args.no_progress, total=total,
                                    resume=args.resume or bool(args.session), max_in_flight=args.max_in_flight)
            for ack in result.rejected:
                print(f"frame {ack.seq} rejected: {ack.field}: {ack.error}", file=sys.stderr)
            stats = session.stats()
            if args.json:
                print(json.dumps(stats, separators=(",", ":")), flush=True)
            else:
                print(json.dumps(stats, indent=2), file=sys.stderr)
        elif args.command == "query":
            print(json.dumps(client.session(args.session_id).query(args.text, top_k=args.top_k), indent=2))
        elif args.command == "segment":
            print(json.dumps(client.session(args.session_id).segment(args.classes), indent=2))
        elif args.command == "export":
            print(client.session(args.session_id).export(args.path, format=args.format, semantics=args.semantics))
        elif args.command == "render":
            import numpy as np

            pose = np.loadtxt(args.pose_file).reshape(4, 4) if args.pose_file else np.asarray(args.pose).reshape(4, 4)
            options = {"score_range": args.score_range} if args.score_range else {}
            out = client.session(args.session_id).render(
                pose, args.intrinsics, args.size[0], args.size[1], args.mode, text=args.text,
                classes=args.classes, raw=args.raw, **options,
            )
            out.save(args.path)
            info = {"path": args.path, "media_type": out.media_type, "shape": list(out.image.shape),
                    "dtype": str(out.image.dtype), "render_ms": float(out.headers.get("x-render-ms", "nan"))}
            if out.score_range is not None:
                info["score_range"] = list(out.score_range)
            print(json.dumps(info, indent=2))
        elif args.command == "stats":
            print(json.dumps(client.session(args.session_id).stats(), indent=2))
        elif args.command == "list":
            print(json.dumps(client.sessions(), indent=2))
    except ServiceError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except grpc.RpcError as exc:
        print(f"error: {exc.code().name}: {exc.details()}", file=sys.stderr)
        return 1
    finally:
        client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
