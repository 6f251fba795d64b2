"""Presets chosen by a sweep: per method, the setting with the lowest mean metric over chosen validation streams
(at least MIN_TRIALS trials per cell), unless the paper's default setting is within the trial spread of it (then
the default is kept: a difference the trials cannot tell apart is no reason to move); the winner's margin over the
runner-up and over `none`, each with its spread, recorded beside the choice. Written as a preset file (edge_runtime/presets) or into a copy of the bundle (manifest presets replaced, every
file's sha256 recomputed), with a record of which streams chose them."""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from proxytta_edge.adapters.atomic import atomic_write_text
from proxytta_edge.adapters.errors import KitError
from proxytta_edge.edge_runtime.methods import method_table
from proxytta_edge.edge_runtime.presets import presets_document, spec_from_dict

from .aggregate import collect, method_settings
from .store import Store

MIN_TRIALS = 3  # trials per cell a choice needs: with one, the spread that says whether cells differ is unknown


def _spread(row: dict[str, Any], metric: str) -> float:
    """The trial-to-trial std of a setting's metric, averaged over the streams."""
    return float(np.mean([s[metric]["std"] for s in row["per_stream"].values()]))


def _margin(a: dict[str, Any] | None, b: dict[str, Any], metric: str) -> dict[str, float] | None:
    """How much better `b` is than `a` (a − b, > 0: b better), with the spread of that difference."""
    if a is None:
        return None
    return {"value": a["value"] - b["value"], "spread": float(np.hypot(_spread(a, metric), _spread(b, metric)))}


def decide(rows: list[dict[str, Any]], default: dict[str, Any] | None, none: dict[str, Any] | None,
           metric: str = "mae_mm") -> dict[str, Any]:
    """Choose among a method's complete settings (aggregate.method_settings rows): the lowest metric wins unless
    `default` (the row of the paper's setting, or None when it was not swept) is within the spread of the
    winner's margin over it. Returns the chosen row, the winner, and the margins with their spreads."""
    ranked = sorted(rows, key=lambda r: r["value"])
    win = ranked[0]
    chosen, kept = win, False
    if default is not None and default is not win:
        m = _margin(default, win, metric)
        if m["value"] <= m["spread"]:
            chosen, kept = default, True
    return {"chosen": chosen, "winner": win, "kept_default": kept,
            "over_runner_up": _margin(ranked[1] if len(ranked) > 1 else None, win, metric),
            "over_none": _margin(none, chosen, metric),
            "default_setting": default["setting"] if default is not None else None}


def _profile(doc: dict[str, Any]) -> str:
    """The sweep bundle's profile name (the paper's settings differ indoors and outdoors)."""
    try:
        name = json.loads((Path(doc["bundle"]) / "manifest.json").read_text())["profile"]["name"]
    except (OSError, KeyError, TypeError, ValueError):
        return "indoor"  # a moved bundle: the kit's default profile
    return name if name in ("indoor", "outdoor") else "indoor"


def _matches(row: dict[str, Any], paper: dict[str, Any]) -> bool:
    """The row's swept fields all equal the paper's setting of the method."""
    return all(k in paper and paper[k] == v for k, v in row["setting"].items() if k != "mode")


def choose(sweep_dir: str | Path, streams: list[str] | None = None, metric: str = "mae_mm",
           methods: list[str] | None = None, mode: str = "adapt-then-predict",
           min_trials: int = MIN_TRIALS) -> tuple[dict[str, Any], dict[str, Any]]:
    """(presets by method name as MethodSpec, the record of each choice: decide's margins and spreads). Only
    settings run in `mode` count (a preset holds no mode) and only those complete on every chosen stream."""
    store = Store(sweep_dir)
    doc = store.read_grid()
    entries = [e for e in collect(store, doc) if e["setting"].get("mode", "adapt-then-predict") == mode]
    known = sorted({e["data"] for e in entries} | {e["stream"] for e in entries})
    for s in streams or []:
        if s not in known:
            raise KitError(f"--streams: '{s}' is not a stream of the sweep {sweep_dir} (it has: {', '.join(known)})")
    chosen_data = sorted({e["data"] for e in entries if streams is None or e["data"] in streams or e["stream"] in streams})
    trials = doc["grid"]["trials"]
    if trials < min_trials:
        raise KitError(f"{sweep_dir}: the sweep ran {trials} trial(s) per cell; tune needs at least {min_trials} to "
                       f"tell settings apart from trial noise (re-run it with trials = {min_trials}: the cells it "
                       "has are kept)")
    table = {m: [r for r in rows if r["complete"] and np.isfinite(r["value"])]
             for m, rows in method_settings(entries, metric, streams).items()}
    none_rows = table.get("none") or []
    paper = method_table(_profile(doc))
    wanted = methods or [m for m in table if table[m]]
    presets, record = {}, {}
    for name in wanted:
        if not table.get(name):
            raise KitError(f"method '{name}': no setting of the sweep is complete on the chosen streams "
                           f"(run the missing cells with `proxytta sweep --out {sweep_dir}`)")
        if name == "none":
            continue  # nothing to tune
        base = paper[name].to_dict() if name in paper else {}
        default = next((r for r in table[name] if base and _matches(r, base)), None)
        d = decide(table[name], default, none_rows[0] if none_rows else None, metric)
        b = d["chosen"]
        presets[name] = spec_from_dict(b["spec"], f"{sweep_dir}: {name}")
        record[name] = {"streams": chosen_data, "metric": metric, "value": b["value"], "setting": b["setting"],
                        "latency_ms": b["latency_ms"], "trials": trials, "spread": _spread(b, metric),
                        "winner": d["winner"]["setting"], "winner_value": d["winner"]["value"],
                        "kept_default": d["kept_default"], "default_setting": d["default_setting"],
                        "over_runner_up": d["over_runner_up"], "over_none": d["over_none"],
                        "frames": doc["grid"]["frames"], "mode": mode, "sweep": str(Path(sweep_dir).resolve()),
                        "bundle_hash": doc["bundle_hash"], "chosen": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if not presets:
        raise KitError(f"{sweep_dir}: no method to tune (the sweep has only 'none' or nothing complete)")
    return presets, record


def write_preset_file(path: str | Path, presets: dict[str, Any], record: dict[str, Any]) -> Path:
    atomic_write_text(path, presets_document(presets, record))
    return Path(path)


def write_bundle(source: str | Path, out: str | Path, presets: dict[str, Any], record: dict[str, Any],
                 expect_hash: str | None = None) -> Path:
    """A new bundle folder: `source` copied, manifest presets replaced, `presets_chosen` recorded, hashes
    recomputed from the copied files. Staged in a sibling folder and renamed, so `out` is whole or absent."""
    from proxytta_edge.edge_runtime.bundle import MANIFEST, load_bundle, sha256_file

    from .grid import bundle_hash

    src = load_bundle(source)  # refuses an altered source bundle before anything is copied
    if expect_hash is not None and bundle_hash(src.manifest) != expect_hash:
        raise KitError(f"{source}: not the bundle the sweep ran (its graphs/weights differ); presets chosen on one "
                       f"model do not carry over to another")
    out = Path(out)
    if out.exists():
        raise KitError(f"{out}: already exists (tune writes a new bundle folder; choose another --out)")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        manifest = json.loads(json.dumps(src.manifest))
        for name in manifest["files"]:
            shutil.copy2(src.path / name, staging / name)
        manifest["files"] = {name: sha256_file(staging / name) for name in manifest["files"]}
        manifest["presets"] = {**manifest["presets"], **{n: s.to_dict() for n, s in presets.items()}}
        manifest["presets_chosen"] = {**manifest.get("presets_chosen", {}), **record}
        atomic_write_text(staging / MANIFEST, json.dumps(manifest, indent=2))
        os.rename(staging, out)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    load_bundle(out)  # the written bundle passes the device's own checks
    return out
