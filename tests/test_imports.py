"""The house's import graph: no module of the kit reaches itself again through its imports, and the layers import
one way (edge_runtime never imports export). Every import statement counts, the lazy ones inside functions too: a
circle through a lazy import still ties two modules together. A module opened by name from a registry
(`adapters.source.open_source` looking up a scheme's reader, the pairing or the corruption wrapper with
`importlib.import_module`) is a plugin lookup, not an import: the plugin depends on `source`, never the reverse."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the package-dir mapping of pyproject.toml: folder → import name
PACKAGES = {"proxytta": "proxytta_edge", "adapters": "proxytta_edge.adapters",
            "export": "proxytta_edge.export", "edge_runtime": "proxytta_edge.edge_runtime",
            "sweeps": "proxytta_edge.sweeps"}


def _modules() -> dict[str, Path]:
    out = {}
    for folder, name in PACKAGES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([name, *parts])] = path
    return out


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph() -> dict[str, set[str]]:
    """Each kit module → the kit modules it imports (a `from package import name` counts the submodule when
    `name` is one)."""
    mods = _modules()
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(name, path.name == "__init__.py", node)
                targets.add(base)
                targets.update(f"{base}.{a.name}" for a in node.names)
        graph[name] = {t for t in targets if t in mods and t != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_house_has_no_import_circle():
    graph = import_graph()
    assert len(graph) > 50  # the walk found the kit's modules
    assert cycles(graph) == []


def test_the_cycle_finder_finds_a_circle_through_a_lazy_import():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_edge_runtime_never_imports_export():
    graph = import_graph()
    bad = {m: sorted(t for t in ts if t.startswith("proxytta_edge.export"))
           for m, ts in graph.items() if m.startswith("proxytta_edge.edge_runtime")}
    assert {m: ts for m, ts in bad.items() if ts} == {}
