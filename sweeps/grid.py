"""The grid of a sweep: what is swept (from the command line or a TOML file) and its cells.

A setting is one point of the product of the swept values. Method overrides apply as `replay --lr ...` applies
them, with one rule that keeps method names meaningful: a loss weight is swept only on methods whose preset uses
that term (w_sm on methods with w_sm > 0, w_proxy on methods with w_proxy > 0), since turning a weight on would
make another method (lz-lsm with w_proxy > 0 is proxytta-fast); `none` takes no override. A cell's key covers
what decides its figures, so a method that ignores a swept value is computed once for all its values."""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

from proxytta_edge.adapters.errors import KitError
from proxytta_edge.edge_runtime.methods import NOTHING, MethodSpec

METHOD_PARAMS: dict[str, type] = {"lr": float, "inner_iter": int, "w_z": float, "w_sm": float, "w_proxy": float}
MODES = ("adapt-then-predict", "low-latency")
SWEPT = (*METHOD_PARAMS, "mode", "corruptions")
TOML_KEYS = ("bundle", "data", "methods", "trials", "frames", "threads", "grid")
CELL_FORMAT = 2  # bump when what a cell computes changes, so stored cells of the old kind are not reused
# the code a cell's figures come from (frames in, the runtime, the engine factory): its hash is part of every key
KIT_CODE = ("adapters", "edge_runtime", "defaults.py", "sweeps/cell.py")


class GridError(KitError):
    pass


@dataclass
class Grid:
    bundle: str
    data: list[str]
    methods: list[str]
    trials: int = 1
    frames: int | None = None
    threads: int = 1  # per task: intra-op threads of onnxruntime and torch
    values: dict[str, list[Any]] = field(default_factory=dict)  # swept key -> values (SWEPT)

    def swept(self) -> list[str]:
        """Setting keys with more than one value, in SWEPT order (the axes of plots)."""
        return [k for k in SWEPT if k != "corruptions" and len(self.values.get(k, [])) > 1]

    def to_dict(self) -> dict[str, Any]:
        return {"bundle": self.bundle, "data": self.data, "methods": self.methods, "trials": self.trials,
                "frames": self.frames, "threads": self.threads, "values": self.values}


@dataclass(frozen=True)
class Cell:
    key: str
    data: str  # the stream URI as replayed (with its corruption)
    stream: str  # the stream as given to the sweep
    corruption: str | None
    method: dict[str, Any]  # MethodSpec.to_dict() with the setting applied
    mode: str
    trial: int
    frames: int | None

    def to_dict(self) -> dict[str, Any]:
        return {"key": self.key, "data": self.data, "stream": self.stream, "corruption": self.corruption,
                "method": self.method, "mode": self.mode, "trial": self.trial, "frames": self.frames}


def parse_list(text: str | None, kind: type, name: str) -> list[Any] | None:
    """`--lr 1e-4,2e-4` → [0.0001, 0.0002]; None stays None."""
    if text is None:
        return None
    out = []
    for part in (p.strip() for p in str(text).split(",")):
        if not part:
            continue
        try:
            out.append(kind(part))
        except ValueError:
            raise GridError(f"--{name.replace('_', '-')}: '{part}' is not {'an integer' if kind is int else 'a number'}") from None
    if not out:
        raise GridError(f"--{name.replace('_', '-')}: no values given")
    return out


def load_grid_file(path: str | Path) -> dict[str, Any]:
    """A grid TOML file: top-level bundle, data (list), methods (list), trials, frames, threads; [grid] with a
    list per swept key. Wrong keys or types are refused with the file named."""
    path = Path(path)
    if not path.is_file():
        raise GridError(f"{path}: no such grid file")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise GridError(f"{path}: not valid TOML: {exc}") from None
    for key in doc:
        if key not in TOML_KEYS:
            raise GridError(f"{path}: unknown key '{key}' (known: {', '.join(TOML_KEYS)})")
    for key in ("data", "methods"):
        if key in doc and (not isinstance(doc[key], list) or not all(isinstance(v, str) for v in doc[key])):
            raise GridError(f"{path}: '{key}' must be a list of strings")
    for key in ("trials", "frames", "threads"):
        if key in doc and (not isinstance(doc[key], int) or isinstance(doc[key], bool)):
            raise GridError(f"{path}: '{key}' must be an integer, got {doc[key]!r}")
    if "bundle" in doc and not isinstance(doc["bundle"], str):
        raise GridError(f"{path}: 'bundle' must be a string")
    grid = doc.get("grid", {})
    if not isinstance(grid, dict):
        raise GridError(f"{path}: [grid] must be a table of swept key = [values]")
    for key, values in grid.items():
        if key not in SWEPT:
            raise GridError(f"{path}: [grid] unknown key '{key}' (known: {', '.join(SWEPT)})")
        if not isinstance(values, list) or not values:
            raise GridError(f"{path}: [grid] {key} must be a non-empty list, got {values!r}")
        kind = METHOD_PARAMS.get(key, str)
        for v in values:
            ok = isinstance(v, str) if kind is str else (isinstance(v, int) if kind is int else isinstance(v, (int, float)))
            if not ok or isinstance(v, bool):
                raise GridError(f"{path}: [grid] {key} values must be {kind.__name__}, got {v!r}")
    return doc


def check_values(values: dict[str, list[Any]]) -> None:
    for v in values.get("lr", []):
        if v <= 0:
            raise GridError(f"lr must be > 0, got {v}")
    for k in ("inner_iter", "w_z", "w_sm", "w_proxy"):
        for v in values.get(k, []):
            if v < 0:
                raise GridError(f"{k} must be >= 0, got {v}")
    for v in values.get("mode", []):
        if v not in MODES:
            raise GridError(f"mode must be one of {', '.join(MODES)}, got '{v}'")
    for v in values.get("corruptions", []):
        parse_corruption(v)


def parse_corruption(text: str) -> str | None:
    """'none' → None; 'NAME:SEVERITY' → its canonical spelling (adapters.corruptions); anything else is refused."""
    from proxytta_edge.adapters.corruptions import Corruption

    if text in ("none", ""):
        return None
    try:
        return str(Corruption.parse(text))
    except ValueError as exc:
        raise GridError(f"--corruptions '{text}': {exc}") from None


def with_corruption(uri: str, corruption: str | None) -> str:
    """The stream URI with `corrupt=NAME:SEVERITY` added to its query, URL-encoded (':' may stay, RFC 3986)."""
    if corruption is None:
        return uri
    base, _, query = uri.partition("?")
    if re.search(r"(^|&)corrupt=", query):
        raise GridError(f"{uri}: already has corrupt= in its query; sweep corruptions on the plain stream")
    extra = "corrupt=" + quote(corruption, safe=":")
    return f"{base}?{query}&{extra}" if query else f"{base}?{extra}"


def applies(param: str, base: MethodSpec) -> bool:
    """Whether a swept method parameter is applied to a method (see the module docstring)."""
    if base.updates == NOTHING:  # none, bn-adapt: no gradient steps, so no optimiser or loss settings
        return False
    if param == "w_sm":
        return base.w_sm > 0
    if param == "w_proxy":
        return base.w_proxy > 0
    return True


def settings(grid: Grid) -> list[dict[str, Any]]:
    """Every point of the grid (one dict per setting: swept key -> value), in a stable order. Corruptions are
    not part of a setting: a corrupted stream is another stream."""
    keys = [k for k in SWEPT if k != "corruptions" and grid.values.get(k)]
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid.values[k] for k in keys))]


def method_for(base: MethodSpec, setting: dict[str, Any]) -> MethodSpec:
    return base.with_overrides(**{k: v for k, v in setting.items() if k in METHOD_PARAMS and applies(k, base)})


def effective(base: MethodSpec, setting: dict[str, Any]) -> dict[str, Any]:
    """The part of a setting that reaches this method (what its cell depends on)."""
    return {k: v for k, v in setting.items() if k not in METHOD_PARAMS or applies(k, base)}


def cell_key(bundle_hash: str, data: str, spec: MethodSpec, mode: str, trial: int, frames: int | None,
             context: dict[str, Any] | None = None) -> str:
    """sha256 of what decides a cell's figures: the bundle's files, the stream (its URI with the path absolute, and
    the identity of what is on disk there), the method's full settings (not its description), the mode, the trial,
    the frame limit, and the `context` of the sweep (`sweep_context`: the kit's version and code, the guard and
    monitor settings, the threads)."""
    method = {k: v for k, v in spec.to_dict().items() if k != "description"}
    data = absolute_uri(data)
    blob = json.dumps({"cell": CELL_FORMAT, "bundle": bundle_hash, "data": data, "data_identity": data_identity(data),
                       "method": method, "mode": mode, "trial": trial, "frames": frames, "backend": "onnx",
                       "precision": "fp32", "context": context or {}}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def _uri_path(uri: str) -> tuple[str, str, str] | None:
    scheme, sep, rest = uri.partition(":")
    if not sep or not re.fullmatch(r"[a-z0-9-]+", scheme):
        return None
    path, q, query = rest.partition("?")
    return scheme, path, q + query


def absolute_uri(uri: str) -> str:
    """The URI with its path made absolute where it names something on disk: `tum:data/fr1` and
    `tum:/home/me/data/fr1` are one stream, and a worker in another folder reads the same files."""
    parts = _uri_path(uri)
    if parts is None or not parts[1]:
        return uri
    scheme, path, query = parts
    p = Path(path).expanduser()
    if p.is_absolute() or not p.exists():
        return uri
    return f"{scheme}:{p.resolve()}{query}"


def data_identity(uri: str) -> list[Any] | None:
    """What tells one recording on disk from another under the same path: name, size and mtime of the path and of
    its entries (and of each run's index, the file a recording grows by); None for a source not on disk."""
    parts = _uri_path(uri)
    p = Path(parts[1]).expanduser() if parts and parts[1] else None
    if p is None or not p.exists():
        return None

    def stat(q: Path) -> list[Any]:
        st = q.stat()
        return [q.relative_to(p).as_posix() if q != p else ".", st.st_size, st.st_mtime_ns]

    if p.is_file():
        return [stat(p)]
    entries = sorted(p.iterdir())
    indexes = [e / "index.jsonl" for e in entries if (e / "index.jsonl").is_file()]
    return [stat(q) for q in [p, *entries, *indexes]]


def kit_fingerprint(root: Path | None = None) -> dict[str, str]:
    """The kit's version and the sha256 of the source a cell runs (KIT_CODE, under `root`: the installed package by
    default, hashed once per process), so that a cell computed by other code is never reused."""
    from importlib import metadata

    try:
        version = metadata.version("proxytta-edge")
    except metadata.PackageNotFoundError:
        version = "unknown"
    return {"version": version, "code": _code_hash(root) if root is not None else _installed_code_hash()}


@functools.cache
def _installed_code_hash() -> str:
    import proxytta_edge

    return _code_hash(Path(proxytta_edge.__file__).resolve().parent.parent)


def _code_hash(root: Path) -> str:
    h = hashlib.sha256()
    for rel in KIT_CODE:
        top = _package_dir(root, rel)
        for f in sorted(top.rglob("*.py")) if top.is_dir() else [top]:
            h.update(f.relative_to(top.parent).as_posix().encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:24]


def _package_dir(root: Path, rel: str) -> Path:
    """Where a KIT_CODE entry lives: the installed layout (proxytta_edge/edge_runtime) or the checkout's
    (edge_runtime, proxytta/defaults.py)."""
    for candidate in (root / "proxytta_edge" / rel, root / rel, root / "proxytta" / rel):
        if candidate.exists():
            return candidate
    raise KitError(f"the kit's source '{rel}' is not under {root}")


def sweep_context(threads: int) -> dict[str, Any]:
    """What every cell of a sweep shares and its figures depend on: the kit (version and code), the guard and
    monitor settings the cells run with (the engine's defaults), the intra-op threads."""
    from proxytta_edge.edge_runtime.guard import GuardConfig
    from proxytta_edge.edge_runtime.monitor import MonitorConfig

    return {"kit": kit_fingerprint(), "guard": dataclasses.asdict(GuardConfig()),
            "monitor": dataclasses.asdict(MonitorConfig()), "threads": threads}


def bundle_hash(manifest: dict[str, Any]) -> str:
    """The identity of a bundle's graphs and weights: the sha256 of its manifest's file hashes. Presets are not
    part of it (a cell's key holds the method's full settings), so a re-tuned bundle reuses the same cells."""
    return hashlib.sha256(json.dumps(manifest["files"], sort_keys=True).encode()).hexdigest()[:24]


def expand(grid: Grid, table: dict[str, MethodSpec], bhash: str) -> tuple[list[Cell], list[dict[str, Any]]]:
    """The grid's distinct cells, and per (stream, setting, method) which cells answer it:
    [{"stream", "data", "setting", "method", "keys": [key per trial]}]."""
    from proxytta_edge.edge_runtime.methods import get_method

    check_values(grid.values)
    bases = {name: get_method(name, table=table) for name in grid.methods}
    cells: dict[str, Cell] = {}
    index: list[dict[str, Any]] = []
    context = sweep_context(grid.threads)
    corruptions = [parse_corruption(c) for c in grid.values.get("corruptions", ["none"])]
    for stream in grid.data:
        for corruption in corruptions:
            data = with_corruption(absolute_uri(stream), corruption)
            for setting in settings(grid):
                for name, base in bases.items():
                    spec = method_for(base, setting)
                    mode = setting.get("mode", "adapt-then-predict")
                    keys = []
                    for trial in range(grid.trials):
                        key = cell_key(bhash, data, spec, mode, trial, grid.frames, context)
                        keys.append(key)
                        cells.setdefault(key, Cell(key, data, stream, corruption, spec.to_dict(), mode, trial,
                                                   grid.frames))
                    index.append({"stream": stream, "data": data, "setting": setting, "method": name,
                                  "effective": effective(base, setting), "spec": spec.to_dict(), "keys": keys})
    return list(cells.values()), index
