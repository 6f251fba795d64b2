"""Presets chosen by a sweep: per method, the setting with the lowest mean metric over chosen validation streams,
written as a preset file (edge_runtime/presets) or into a copy of the bundle (manifest presets replaced, every
file's sha256 recomputed), with a record of which streams chose them."""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from proxytta_edge.adapters.atomic import atomic_write_text
from proxytta_edge.adapters.errors import KitError
from proxytta_edge.edge_runtime.presets import presets_document, spec_from_dict

from .aggregate import best_settings, collect
from .store import Store


def choose(sweep_dir: str | Path, streams: list[str] | None = None, metric: str = "mae_mm",
           methods: list[str] | None = None, mode: str = "adapt-then-predict") -> tuple[dict[str, Any], dict[str, Any]]:
    """(presets by method name as MethodSpec, the record of each choice). Only settings run in `mode` count
    (a preset holds no mode) and only those complete on every chosen stream."""
    store = Store(sweep_dir)
    doc = store.read_grid()
    entries = [e for e in collect(store, doc) if e["setting"].get("mode", "adapt-then-predict") == mode]
    known = sorted({e["data"] for e in entries} | {e["stream"] for e in entries})
    for s in streams or []:
        if s not in known:
            raise KitError(f"--streams: '{s}' is not a stream of the sweep {sweep_dir} (it has: {', '.join(known)})")
    chosen_data = sorted({e["data"] for e in entries if streams is None or e["data"] in streams or e["stream"] in streams})
    best = best_settings(entries, metric, streams)
    wanted = methods or [m for m in best]
    presets, record = {}, {}
    for name in wanted:
        if name not in best:
            raise KitError(f"method '{name}': no setting of the sweep is complete on the chosen streams "
                           f"(run the missing cells with `proxytta sweep --out {sweep_dir}`)")
        b = best[name]
        spec = spec_from_dict(b["spec"], f"{sweep_dir}: {name}")
        if spec.name == "none":
            continue  # nothing to tune
        presets[name] = spec
        record[name] = {"streams": chosen_data, "metric": metric, "value": b["value"], "setting": b["setting"],
                        "latency_ms": b["latency_ms"], "trials": doc["grid"]["trials"],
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
