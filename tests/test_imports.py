"""The import structure of the tree: no import circle, the layers import only what they may.

Static: every module of ``src/``, ``server/`` and ``client/src/`` is parsed (nothing is imported), so a
circle hidden behind a function-level import counts as one too (it is a circle as soon as both
functions have run). ``if TYPE_CHECKING:`` blocks are not imports.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE_ROOTS = (ROOT / "src", ROOT / "server", ROOT / "client" / "src")
PROTO = "embodiedsplat_proto"
# the server modules that may speak protobuf: the gRPC front end and its wire decoder
GRPC_LAYER = {"embodiedsplat_server.grpc_service", "embodiedsplat_server.codec"}


def discover(roots=SOURCE_ROOTS) -> dict[str, Path]:
    """Dotted module name -> file, for every package under the source roots."""
    modules = {}
    for root in roots:
        for path in sorted(root.rglob("*.py")):
            rel = path.relative_to(root).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            if parts and all((root.joinpath(*parts[:i]) / "__init__.py").exists() for i in range(1, len(parts))):
                modules[".".join(parts)] = path
    return modules


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _import_nodes(tree: ast.AST):
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def imported_names(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The absolute names ``name`` imports (``from pkg import sub`` names ``pkg.sub`` when it is a module)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in _import_nodes(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
            continue
        if node.level:
            base = package.split(".")
            base = base[: len(base) - node.level + 1]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module
        out.add(target)
        out.update(f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in known)
    return out


def build_graph(roots=SOURCE_ROOTS) -> dict[str, set[str]]:
    """Module -> the tree's modules it makes Python execute: the imported module and its packages, except
    the packages of the importer itself (already being initialised when it runs)."""
    known = discover(roots)
    graph = {}
    for name, path in known.items():
        own = {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)}
        edges = set()
        for target in imported_names(name, path, known):
            parts = target.split(".")
            for i in range(1, len(parts) + 1):
                dep = ".".join(parts[:i])
                if dep in known and dep not in own and dep != name:
                    edges.add(dep)
        graph[name] = edges
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each as one circle's path."""
    index, low, on_stack, stack, comps = {}, {}, set(), [], []

    def visit(v: str) -> None:   # recursion depth is bounded by the module count
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [_circle(graph, set(c)) for c in comps]


def _circle(graph: dict[str, set[str]], comp: set[str]) -> list[str]:
    """One concrete circle through a strongly connected component: a -> b -> ... -> a (BFS back to the start)."""
    start = min(comp)
    prev, frontier = {start: None}, [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & comp):
                if w == start:
                    path = [v]
                    while prev[path[-1]] is not None:
                        path.append(prev[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"{sorted(comp)} is not strongly connected")


def raw_imports() -> dict[str, set[str]]:
    """Module -> every name it imports (in the tree or not)."""
    known = discover()
    return {name: imported_names(name, path, known) for name, path in known.items()}


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


# --- the checker itself ------------------------------------------------------------------------


def test_find_cycles_names_a_circle_and_passes_a_tree():
    tree = {"a": {"b", "c"}, "b": {"c"}, "c": set(), "d": {"a"}}
    assert find_cycles(tree) == []
    assert find_cycles({**tree, "c": {"d"}}) == [["a", "c", "d", "a"]]    # the shortest circle through "a"
    two = find_cycles({**tree, "c": {"d"}, "e": {"f"}, "f": {"e"}})
    assert sorted(two) == [["a", "c", "d", "a"], ["e", "f", "e"]]
    assert find_cycles({"x": {"x"}}) == []          # a self-import is no circle between modules


def test_graph_resolves_relative_imports_and_packages(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from .a import f\n")
    (pkg / "a.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .b import g\n"
                              "def f():\n    from .sub import c\n")
    (pkg / "b.py").write_text("from . import a\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "c.py").write_text("from ..b import x\nimport pkg.a\n")
    g = build_graph((tmp_path,))
    assert g["pkg"] == {"pkg.a"}
    assert g["pkg.a"] == {"pkg.sub", "pkg.sub.c"}      # the function-level import counts, TYPE_CHECKING does not
    assert g["pkg.b"] == {"pkg.a"}                     # ``from . import a`` is the submodule
    assert g["pkg.sub.c"] == {"pkg.b", "pkg.a"}        # its own packages are not edges
    assert find_cycles(g) == [["pkg.a", "pkg.sub.c", "pkg.a"]]


# --- the tree ----------------------------------------------------------------------------------


def test_no_import_circle():
    graph = build_graph()
    assert {"embodiedsplat", "embodiedsplat_server", "embodiedsplat_client", PROTO} <= set(graph)
    cycles = find_cycles(graph)
    assert not cycles, "import circles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_protobuf_stays_in_the_grpc_layer():
    imports = raw_imports()
    users = {m for m, names in imports.items() if any(_under(n, PROTO) for n in names)}
    server = {m for m in users if _under(m, "embodiedsplat_server")}
    assert server <= GRPC_LAYER, f"server modules outside the gRPC layer import {PROTO}: {sorted(server - GRPC_LAYER)}"
    assert "embodiedsplat_server.grpc_service" in server     # the check looks at the right names
    engine = sorted(m for m in users if _under(m, "embodiedsplat"))
    assert not engine, f"engine modules import the wire code: {engine}"
    private = {m: sorted(n for n in names if _under(n, "embodiedsplat_client") and "._" in n)
               for m, names in imports.items() if not _under(m, "embodiedsplat_client")}
    private = {m: n for m, n in private.items() if n}
    assert not private, f"modules import the client's private modules: {private}"


def test_client_imports_neither_torch_nor_the_engine():
    for name, names in raw_imports().items():
        if _under(name, "embodiedsplat_client") or _under(name, PROTO):
            roots = {n.split(".")[0] for n in names}
            assert not roots & {"torch", "embodiedsplat", "embodiedsplat_server", "numba"}, (name, sorted(roots))
