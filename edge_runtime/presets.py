"""Preset files: method settings chosen outside a bundle (by `proxytta tune`), taken by `replay`/`run --presets FILE`.

A preset file is JSON (no pickle, no TOML writer needed on a device):

    {"schema": "proxytta-presets/1",
     "presets": {"proxytta-fast": {<every MethodSpec field>}, ...},
     "chosen":  {"proxytta-fast": {"streams": [URI, ...], "metric": "mae_mm", "value": 41.2, ...}, ...}}

`presets` replace the bundle's presets of the same name (other methods keep the bundle's); `chosen` records how
each was picked and is informational. Device side: imports nothing beyond the standard library and methods.py."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from proxytta_edge.adapters.errors import KitError

from .methods import MethodSpec

SCHEMA = "proxytta-presets/1"
_DERIVED = ("variant",)  # written by MethodSpec.to_dict for readers, recomputed from the other fields


class PresetError(KitError):
    pass


def _accepts(f: dataclasses.Field, value: Any) -> bool:
    """JSON type check of one MethodSpec field, from its default (ints are fine where floats are expected)."""
    if value is None:
        return "None" in str(f.type)
    if f.default is dataclasses.MISSING:
        return isinstance(value, str)
    kind = type(f.default)
    if kind is bool:
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    if kind is float:
        return isinstance(value, (int, float))
    return isinstance(value, kind) if f.default is not None else True


def _expected(f: dataclasses.Field) -> str:
    kind = str if f.default is dataclasses.MISSING else type(f.default)
    return {bool: "true or false", float: "a number", int: "an integer", str: "a string"}.get(kind, "a value")


def spec_from_dict(d: Any, where: str) -> MethodSpec:
    """A MethodSpec from a preset entry, refusing unknown, missing or mistyped fields (one line naming `where`)."""
    fields = {f.name: f for f in dataclasses.fields(MethodSpec)}
    if not isinstance(d, dict):
        raise PresetError(f"{where}: expected an object of method fields, got {type(d).__name__}")
    unknown = sorted(set(d) - set(fields) - set(_DERIVED))
    if unknown:
        raise PresetError(f"{where}: unknown field(s) {', '.join(unknown)} (known: {', '.join(fields)})")
    missing = [n for n, f in fields.items() if f.default is dataclasses.MISSING and n not in d]
    if missing:
        raise PresetError(f"{where}: field(s) {', '.join(missing)} missing")
    for key, value in d.items():
        if key in fields and not _accepts(fields[key], value):
            raise PresetError(f"{where}: field '{key}' must be {_expected(fields[key])}, got {value!r}")
    if d.get("lr", 1.0) <= 0 or d.get("inner_iter", 0) < 0 or any(d.get(k, 0) < 0 for k in ("w_z", "w_sm", "w_proxy")):
        raise PresetError(f"{where}: lr must be > 0, inner_iter and the loss weights >= 0")
    kept = {k: v for k, v in d.items() if k in fields}
    # from_dict (where the kit has it) maps older BatchNorm names onto the current ones
    return MethodSpec.from_dict(kept) if hasattr(MethodSpec, "from_dict") else MethodSpec(**kept)


def load_presets(path: str | Path) -> dict[str, MethodSpec]:
    """The presets of a preset file by method name; a bad file is refused with one line naming it."""
    path = Path(path)
    if not path.is_file():
        raise PresetError(f"{path}: no such preset file (write one with `proxytta tune --presets FILE`)")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PresetError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        found = data.get("schema") if isinstance(data, dict) else type(data).__name__
        raise PresetError(f"{path}: schema is '{found}', expected '{SCHEMA}'")
    presets = data.get("presets")
    if not isinstance(presets, dict) or not presets:
        raise PresetError(f"{path}: field 'presets' must be a non-empty object of method name -> settings")
    out: dict[str, MethodSpec] = {}
    for name, entry in presets.items():
        spec = spec_from_dict(entry, f"{path}: presets.{name}")
        if spec.name != name:
            raise PresetError(f"{path}: presets.{name}: field 'name' is '{spec.name}', expected '{name}'")
        out[name] = spec
    return out


def presets_document(presets: dict[str, MethodSpec], chosen: dict[str, dict[str, Any]] | None = None) -> str:
    """The JSON text of a preset file (what load_presets reads back)."""
    doc = {"schema": SCHEMA, "presets": {n: s.to_dict() for n, s in presets.items()}, "chosen": chosen or {}}
    return json.dumps(doc, indent=2) + "\n"
