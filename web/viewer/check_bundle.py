#!/usr/bin/env python3
"""Check that the /viewer bundle shipped in the Python package was built from the sources in web/viewer/.

``python web/viewer/check_bundle.py``: the hash of the sources (build.mjs, package.json, package-lock.json,
src/*) equals the one ``build.mjs`` recorded in ``viewer_static/build-info.json`` (no npm needed; the tests
run this check too). ``--rebuild``: also rebuild into a temporary folder (``npm ci`` first when
node_modules is absent) and compare every file byte for byte with the shipped ones.
After editing the sources: ``cd web/viewer && npm ci && npm run build``, and commit viewer_static/.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
STATIC = HERE.parents[1] / "server" / "embodiedsplat_server" / "viewer_static"
BUNDLE_FILES = ("index.html", "viewer.css", "viewer.js", "build-info.json")


def source_files(root: Path = HERE) -> list[str]:
    """The files whose bytes define the bundle, in the order build.mjs hashes them."""
    return ["build.mjs", "package.json", "package-lock.json", *sorted(f"src/{p.name}" for p in (root / "src").iterdir())]


def sources_hash(root: Path = HERE) -> str:
    h = hashlib.sha256()
    for f in source_files(root):
        h.update(f"{f}\n".encode())
        h.update((root / f).read_bytes())
        h.update(b"\n")
    return h.hexdigest()


def check_hash(static: Path = STATIC) -> list[str]:
    """Problems found (empty: the bundle's recorded hash is that of the current sources)."""
    info_path = static / "build-info.json"
    if not info_path.is_file():
        return [f"{info_path} is missing: build the viewer (cd web/viewer && npm ci && npm run build)"]
    info = json.loads(info_path.read_text())
    problems = [f"{static / f} is missing" for f in BUNDLE_FILES if not (static / f).is_file()]
    if info.get("sources_sha256") != sources_hash():
        problems.append("the viewer bundle is stale: its sources changed since it was built "
                        "(cd web/viewer && npm ci && npm run build, then commit viewer_static/)")
    if info.get("files") != source_files():
        problems.append(f"build-info.json lists {info.get('files')}, the sources are {source_files()}")
    return problems


def check_rebuild() -> list[str]:
    npm = shutil.which("npm")
    if npm is None:
        return ["--rebuild needs npm"]
    if not (HERE / "node_modules").is_dir():
        subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=HERE, check=True, timeout=600)
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(["node", "build.mjs", tmp], cwd=HERE, check=True, timeout=300)
        return [f"viewer_static/{f} differs from a fresh build" for f in BUNDLE_FILES
                if (Path(tmp) / f).read_bytes() != (STATIC / f).read_bytes()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rebuild", action="store_true", help="rebuild with npm into a temp dir and compare bytes")
    args = ap.parse_args(argv)
    problems = check_hash() + (check_rebuild() if args.rebuild else [])
    for p in problems:
        print(f"check_bundle: {p}", file=sys.stderr)
    if not problems:
        print("check_bundle: viewer_static is current" + (" (rebuilt: identical)" if args.rebuild else ""))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
