"""The import names live under one namespace (proxytta_edge), mapped by setuptools onto the layout's folders, so the
kit never claims the top-level names `adapters` or `export` that PyPI distributions already use."""
import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FOLDERS = {"adapters": "adapters", "export": "export", "edge_runtime": "edge_runtime", "sweeps": "sweeps", "cli": "proxytta"}
BARE = {"adapters", "export", "edge_runtime", "sweeps", "proxytta"}


def _python_files() -> list[Path]:
    skip = {".venv", ".git", "build", "runs"}
    return [p for p in REPO.rglob("*.py") if not skip.intersection(p.relative_to(REPO).parts)]


def test_no_module_imports_a_bare_folder_name():
    bad = []
    for path in _python_files():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else []
            bad += [f"{path.relative_to(REPO)}:{node.lineno}: {n}" for n in names if n.split(".")[0] in BARE]
    assert len(_python_files()) > 50 and not bad, bad


def test_installed_names_map_onto_the_folders(tmp_path):
    """From a directory outside the checkout: the namespaced modules come from the layout's folders, and the bare
    names are not importable at all (a user's own `export` package or the PyPI one would be left alone)."""
    code = ("import importlib, json\n"
            "out = {}\n"
            f"for sub in {sorted(FOLDERS)!r}:\n"
            "    out[sub] = importlib.import_module('proxytta_edge.' + sub).__file__\n"
            f"for bare in {sorted(BARE)!r}:\n"
            "    try:\n"
            "        importlib.import_module(bare); out['bare ' + bare] = 'importable'\n"
            "    except ModuleNotFoundError:\n"
            "        out['bare ' + bare] = 'absent'\n"
            "print(json.dumps(out))")
    import json

    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, check=True)
    out = json.loads(res.stdout)
    for sub, folder in FOLDERS.items():
        assert Path(out[sub]).resolve().parent == REPO / folder, out
    assert all(out[f"bare {b}"] == "absent" for b in BARE), out
