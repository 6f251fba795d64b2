"""From stored cells to figures: per (stream, setting) the `methods` object of `replay --json` (computed by
edge_runtime.replay.summarise over the cells' rows, so the numbers are replay's), and the best setting per method."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from proxytta_edge.edge_runtime.metrics import METRICS
from proxytta_edge.edge_runtime.replay import summarise

from .store import Store


def setting_label(setting: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in setting.items()) or "presets"


def collect(store: Store, doc: dict[str, Any]) -> list[dict[str, Any]]:
    """One entry per (stream, setting, method) of the grid: its index entry plus `summary` (replay's per-method
    entry; None while a trial is missing or failed), `rows` and `missing` (trials without a result)."""
    cache: dict[str, Any] = {}
    out = []
    for entry in doc["index"]:
        results = []
        for key in entry["keys"]:
            if key not in cache:
                cache[key] = store.load(key)
            results.append(cache[key])
        done = [r for r in results if r is not None]
        rows = [row for r in done for row in r["result"]["rows"]]
        summary = None
        if len(done) == len(results):
            guards = [r["result"]["guard"] for r in done if r["result"].get("guard") is not None]
            summary = summarise(rows, [entry["method"]], {entry["method"]: guards} if guards else None)[entry["method"]]
        frames = done[0]["result"]["frames"] if done else None
        out.append({**entry, "summary": summary, "rows": rows, "frames": frames,
                    "missing": len(results) - len(done)})
    return out


def by_stream_and_setting(entries: list[dict[str, Any]], trials: int) -> list[dict[str, Any]]:
    """The `sweep --json` results: [{"data", "setting", "frames", "trials", "methods": {NAME: replay entry}}]."""
    groups: dict[tuple[str, str], dict[str, Any]] = {}
    for e in entries:
        k = (e["data"], json.dumps(e["setting"], sort_keys=True))
        g = groups.setdefault(k, {"data": e["data"], "setting": e["setting"], "frames": e["frames"],
                                  "trials": trials, "methods": {}})
        if e["summary"] is not None:
            g["methods"][e["method"]] = e["summary"]
        g["frames"] = g["frames"] or e["frames"]
    return list(groups.values())


def _effective_key(e: dict[str, Any]) -> str:
    return json.dumps(e["effective"], sort_keys=True)


def method_settings(entries: list[dict[str, Any]], metric: str = "mae_mm",
                    streams: list[str] | None = None) -> dict[str, list[dict[str, Any]]]:
    """Per method, each distinct setting that reached it, with the metric's mean over the chosen streams (mean over
    trials per stream first) and the latency median averaged likewise; `complete` says every stream has it."""
    chosen = [e for e in entries if streams is None or e["data"] in streams or e["stream"] in streams]
    datas = sorted({e["data"] for e in chosen})
    out: dict[str, list[dict[str, Any]]] = {}
    for method in dict.fromkeys(e["method"] for e in chosen):
        seen: dict[str, dict[str, Any]] = {}
        for e in (e for e in chosen if e["method"] == method):
            s = seen.setdefault(_effective_key(e), {"setting": e["effective"], "spec": e["spec"], "per_stream": {}})
            if e["summary"] is not None:
                s["per_stream"][e["data"]] = e["summary"]
        rows = []
        for s in seen.values():
            per = s["per_stream"]
            complete = len(per) == len(datas)
            vals = [per[d][metric]["mean"] for d in per]
            lat = [per[d]["latency_ms"]["median"] for d in per]
            rows.append({**s, "complete": complete, "streams": sorted(per),
                         "value": float(np.mean(vals)) if vals else float("nan"),
                         "latency_ms": float(np.mean(lat)) if lat else float("nan")})
        out[method] = rows
    return out


def best_settings(entries: list[dict[str, Any]], metric: str = "mae_mm",
                  streams: list[str] | None = None) -> dict[str, dict[str, Any]]:
    """Per method, its setting with the lowest mean metric among those complete on every chosen stream (all of
    the paper's metrics are errors: lower is better). Ties keep the grid's first."""
    if metric not in METRICS:
        from proxytta_edge.adapters.errors import KitError

        raise KitError(f"metric '{metric}' unknown (choose {', '.join(METRICS)})")
    best = {}
    for method, rows in method_settings(entries, metric, streams).items():
        ok = [r for r in rows if r["complete"] and np.isfinite(r["value"])]
        if ok:
            best[method] = min(ok, key=lambda r: r["value"])
    return best


def results_document(grid: Any, out: str | Path, metric: str, outcome: Any = None
                     ) -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any]]:
    """(the `sweep --json` object, the collected entries, the best settings) of a sweep folder: `grid` the
    sweep's Grid (its trials), `outcome` what `run_sweep` returned (cells computed now and from the store)."""
    store = Store(out)
    doc = store.read_grid()
    entries = collect(store, doc)
    keys = {k for e in doc["index"] for k in e["keys"]}
    done = sum(store.has(k) for k in keys)
    failed = [{"key": f["cell"]["key"], "data": f["cell"]["data"], "method": f["cell"]["method"]["name"],
               "trial": f["cell"]["trial"], "error": f["error"], "attempts": f["attempts"]}
              for f in store.failures(keys)]
    best = best_settings(entries, metric)
    cells = {"total": len(keys), "done": done, "failed": len(failed)}
    if outcome is not None:
        cells.update(computed=outcome.computed, cached=outcome.cached)
    results = {"bundle": doc["bundle"], "bundle_hash": doc["bundle_hash"], "trials": grid.trials, "metric": metric,
               "cells": cells, "results": by_stream_and_setting(entries, grid.trials),
               "best": {m: {"setting": b["setting"], "value": b["value"], "latency_ms": b["latency_ms"]}
                        for m, b in best.items()},
               "failed": failed}
    return results, entries, best
