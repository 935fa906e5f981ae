"""Generate the Python gRPC code of proto/embodiedsplat/v1/*.proto into the client package.

    python client/gen_proto.py           # (re)generate
    python client/gen_proto.py --check   # exit 1 when the committed code is not current (CI)

Needs grpcio-tools. Imports between generated modules are made package-relative so that the
code lives inside ``embodiedsplat_client._proto`` (the engine owns the ``embodiedsplat`` name).
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO_ROOT = HERE.parent / "proto"
OUT = HERE / "src" / "embodiedsplat_client" / "_proto"
PROTOS = sorted(PROTO_ROOT.glob("embodiedsplat/v1/*.proto"))
_IMPORT = re.compile(r"^from embodiedsplat\.v1 import (\w+_pb2) as", re.MULTILINE)


def generate(dest: Path) -> dict[str, str]:
    from grpc_tools import protoc  # noqa: PLC0415  (build-time dependency only)

    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "protoc", f"-I{PROTO_ROOT}", f"--python_out={tmp}", f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}", *map(str, PROTOS),
        ]
        if protoc.main(args) != 0:
            raise SystemExit("protoc failed")
        files = {}
        for path in sorted(Path(tmp, "embodiedsplat", "v1").glob("*.py*")):
            files[path.name] = _IMPORT.sub(r"from . import \1 as", path.read_text())
    return files


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail when the generated code is stale")
    args = parser.parse_args()
    files = generate(OUT)
    if args.check:
        stale = [n for n, text in files.items() if not (OUT / n).exists() or (OUT / n).read_text() != text]
        if stale:
            print(f"generated code is stale: {', '.join(stale)}; run python client/gen_proto.py", file=sys.stderr)
            return 1
        print("generated code is current")
        return 0
    OUT.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (OUT / name).write_text(text)
    init = OUT / "__init__.py"
    if not init.exists():
        init.write_text('"""Generated from proto/embodiedsplat/v1 by client/gen_proto.py: do not edit."""\n')
    print(f"wrote {', '.join(sorted(files))} to {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
