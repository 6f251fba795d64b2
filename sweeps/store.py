"""The result store of a sweep folder: one JSON file per cell, named by its key and written atomically, so an
interrupted sweep keeps every finished cell and a re-run computes only the cells it does not find.

    DIR/sweep.json          the grid, the bundle and which cells answer each (stream, setting, method)
    DIR/cells/KEY.json      {"cell": {...inputs...}, "result": {"rows": [...], "guard": {...}, "wall_s": ..}}
    DIR/failed/KEY.json     {"cell": {...}, "error": "one line", "attempts": 2, "traceback": "..."}
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from proxytta_edge.adapters.atomic import atomic_write_text
from proxytta_edge.adapters.errors import KitError

GRID_FILE = "sweep.json"


class Store:
    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.cells = self.root / "cells"
        self.failed = self.root / "failed"

    def has(self, key: str) -> bool:
        return (self.cells / f"{key}.json").is_file()

    def load(self, key: str) -> dict[str, Any] | None:
        path = self.cells / f"{key}.json"
        if not path.is_file():
            return None
        try:
            return json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:  # cannot happen with atomic writes; say so if it does
            raise KitError(f"{path}: damaged cell result ({exc}); delete it to recompute the cell") from None

    def save(self, key: str, cell: dict[str, Any], result: dict[str, Any]) -> None:
        atomic_write_text(self.cells / f"{key}.json", json.dumps({"cell": cell, "result": result}))
        (self.failed / f"{key}.json").unlink(missing_ok=True)

    def save_failure(self, key: str, cell: dict[str, Any], error: str, attempts: int, trace: str) -> None:
        atomic_write_text(self.failed / f"{key}.json", json.dumps(
            {"cell": cell, "error": error, "attempts": attempts, "traceback": trace}, indent=1))

    def failures(self, keys: set[str] | None = None) -> list[dict[str, Any]]:
        if not self.failed.is_dir():
            return []
        out = []
        for path in sorted(self.failed.glob("*.json")):
            if keys is None or path.stem in keys:
                out.append(json.loads(path.read_text()))
        return out

    def write_grid(self, doc: dict[str, Any]) -> None:
        atomic_write_text(self.root / GRID_FILE, json.dumps(doc, indent=1))

    def read_grid(self) -> dict[str, Any]:
        path = self.root / GRID_FILE
        if not path.is_file():
            raise KitError(f"{path}: missing (not a sweep folder; make one with `proxytta sweep --out DIR`)")
        try:
            return json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise KitError(f"{path}: not valid JSON ({exc})") from None
