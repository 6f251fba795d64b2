"""The kit's modules import the kit's own modules plainly (no feature detection of a part that always ships),
keep a `__main__` block only at their end, and give one name one meaning."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MODULES = ("edge_runtime/run_options.py", "edge_runtime/service.py", "sweeps/cell.py")


def _own_module(node: ast.AST) -> bool:
    if isinstance(node, ast.ImportFrom):
        return node.level > 0 or (node.module or "").startswith("proxytta_edge")
    return isinstance(node, ast.Import) and any(a.name.startswith("proxytta_edge") for a in node.names)


@pytest.mark.parametrize("rel", MODULES)
def test_no_feature_detection_of_the_kits_own_modules(rel):
    tree = ast.parse((REPO / rel).read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Try):
            caught = {ast.unparse(h.type) for h in node.handlers if h.type is not None}
            if caught & {"ImportError", "ModuleNotFoundError"}:
                assert not any(_own_module(n) for b in node.body for n in ast.walk(b)), \
                    f"{rel}:{node.lineno}: an ImportError guard around the kit's own module"
        if isinstance(node, ast.Call):
            name = ast.unparse(node.func)
            probe = name.endswith(("find_spec", "signature")) or name == "hasattr"
            assert not probe or \
                not any(isinstance(a, ast.Name) and a.id in ("Engine", "MethodSpec") for a in node.args), \
                f"{rel}:{node.lineno}: {name}() probes the kit's own code"


def test_a_main_block_only_at_the_end_of_a_module():
    for path in sorted((REPO / "edge_runtime").glob("*.py")) + sorted((REPO / "proxytta").glob("*.py")):
        body = ast.parse(path.read_text()).body
        mains = [i for i, n in enumerate(body) if isinstance(n, ast.If) and "__main__" in ast.unparse(n.test)]
        assert all(i == len(body) - 1 for i in mains), f"{path.name}: `if __name__ == '__main__'` mid-module"


def test_method_table_means_one_thing():
    from proxytta_edge.edge_runtime import methods, run_options

    assert not hasattr(run_options, "method_table")  # methods.method_table: the built-in presets of a profile
    assert set(methods.method_table("indoor")) >= {"none", "lz", "proxytta-fast"}
