"""The sweep report folder: report.md (per stream and method, mean ± std over trials; best setting per method),
results.json (what `sweep --json` prints) and three plots: MAE over frames for each method's best setting,
accuracy vs latency with the Pareto front, and a heat map of MAE over two swept parameters."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from proxytta_edge.adapters.atomic import atomic_path, atomic_write_text

from .aggregate import method_settings, setting_label

METRIC_LABEL = {"mae_mm": "MAE mm", "rmse_mm": "RMSE mm", "imae_1km": "iMAE 1/km", "irmse_1km": "iRMSE 1/km"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    _plt().close(fig)


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats on both axes (lower latency and lower error), by latency."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], float("inf")
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def plot_frames(entries: list[dict[str, Any]], best: dict[str, dict[str, Any]], path: Path) -> None:
    plt = _plt()
    datas = list(dict.fromkeys(e["data"] for e in entries))
    fig, axes = plt.subplots(len(datas), 1, figsize=(8, 3 * len(datas)), squeeze=False)
    for ax, data in zip(axes[:, 0], datas):
        for method, b in best.items():
            e = next((e for e in entries if e["data"] == data and e["method"] == method
                      and e["effective"] == b["setting"] and e["summary"] is not None), None)
            if e is None:
                continue
            frames = sorted({r["frame"] for r in e["rows"]})
            mae = [np.nanmean([r.get("mae_mm", np.nan) for r in e["rows"] if r["frame"] == f]) for f in frames]
            ax.plot(frames, mae, label=f"{method} ({setting_label(b['setting'])})")
        ax.set_title(data, fontsize=8)
        ax.set_xlabel("frame")
        ax.set_ylabel("MAE mm, mean over trials")
        ax.grid(alpha=0.3)
        if ax.get_lines():
            ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)


def plot_pareto(settings: dict[str, list[dict[str, Any]]], metric: str, path: Path) -> list[tuple[str, str]]:
    """Every complete (method, setting) as a point; returns the front's (method, setting label)."""
    plt = _plt()
    pts, labels = [], []
    fig, ax = plt.subplots(figsize=(7, 5))
    for method, rows in settings.items():
        ok = [r for r in rows if r["complete"]]
        ax.scatter([r["latency_ms"] for r in ok], [r["value"] for r in ok], label=method, s=24)
        for r in ok:
            pts.append((r["latency_ms"], r["value"]))
            labels.append((method, setting_label(r["setting"])))
    front = pareto_front(pts)
    if front:
        ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], drawstyle="steps-post", color="k", lw=1,
                marker="o", ms=11, mfc="none", label="Pareto front")
    ax.set_xlabel("latency ms per frame (median, mean over streams)")
    ax.set_ylabel(f"{METRIC_LABEL.get(metric, metric)} (mean over streams)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)
    return [labels[i] for i in front]


def plot_heatmaps(settings: dict[str, list[dict[str, Any]]], axes_keys: tuple[str, str], metric: str,
                  path: Path) -> list[str]:
    """One panel per method that both parameters reach: the metric averaged over streams and any other swept
    parameter. Returns the methods drawn (none: no file)."""
    a, b = axes_keys
    drawn = {m: rows for m, rows in settings.items()
             if any(a in r["setting"] and b in r["setting"] and r["complete"] for r in rows)}
    if not drawn:
        return []
    plt = _plt()
    fig, axes = plt.subplots(1, len(drawn), figsize=(4.5 * len(drawn), 3.8), squeeze=False)
    for ax, (method, rows) in zip(axes[0], drawn.items()):
        ok = [r for r in rows if r["complete"]]
        xs = sorted({r["setting"][a] for r in ok})
        ys = sorted({r["setting"][b] for r in ok})
        grid = np.full((len(ys), len(xs)), np.nan)
        for i, y in enumerate(ys):
            for j, x in enumerate(xs):
                vals = [r["value"] for r in ok if r["setting"][a] == x and r["setting"][b] == y]
                grid[i, j] = np.mean(vals) if vals else np.nan
        im = ax.imshow(grid, cmap="viridis_r", aspect="auto", origin="lower")
        ax.set_xticks(range(len(xs)), [f"{x:g}" if isinstance(x, float) else str(x) for x in xs], fontsize=7)
        ax.set_yticks(range(len(ys)), [f"{y:g}" if isinstance(y, float) else str(y) for y in ys], fontsize=7)
        lo, hi = np.nanmin(grid), np.nanmax(grid)
        span = hi - lo
        digits = 1 if not span or span >= 1 else min(4, 1 - int(np.floor(np.log10(span))))  # show what differs
        for i in range(len(ys)):
            for j in range(len(xs)):
                if np.isfinite(grid[i, j]):
                    dark = span and (grid[i, j] - lo) / span > 0.5  # viridis_r: high errors are dark
                    ax.text(j, i, f"{grid[i, j]:.{digits}f}", ha="center", va="center", fontsize=7,
                            color="w" if dark else "k")
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        ax.set_title(method, fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.05, label=METRIC_LABEL.get(metric, metric))
    fig.tight_layout()
    _save(fig, path)
    return list(drawn)


def _ms(e: dict[str, Any], k: str) -> str:
    return f"{e[k]['mean']:.1f} ± {e[k]['std']:.1f}"


def _safety(e: dict[str, Any]) -> str:
    """What the guard and the monitor did to a cell's frames (replay's safety_counts): adapted | paused | undone |
    probes/actions | final lr scale, with a flag when the method mostly did not adapt."""
    c = e.get("safety")
    if not c or not c["frames"]:
        return "| | | | |"
    flag = " (mostly not adapted)" if c.get("mostly_paused") or c.get("mostly_undone") else ""
    return (f"| {c['adapted']} | {c['paused']} | {c['undone']} | {c['probes']}/{c['actions']} | "
            f"{c['final_lr_scale']:.3g}{flag}")


def write_report(out: str | Path, entries: list[dict[str, Any]], results: dict[str, Any],
                 best: dict[str, dict[str, Any]], metric: str, swept: list[str],
                 heatmap: tuple[str, str] | None = None, command: str = "") -> Path:
    out = Path(out)
    atomic_write_text(out / "results.json", json.dumps(results, indent=1))
    settings = method_settings(entries, metric)
    md = ["# Sweep report", "", f"Command: `{command}`", "", f"Bundle `{results['bundle']}`, {results['trials']} "
          f"trial(s); cells: {results['cells']['done']} of {results['cells']['total']} done, "
          f"{results['cells']['failed']} failed.", ""]
    md += ["## Per stream and method (mean ± std over trials)", ""]
    head = ("| method | setting | MAE mm | RMSE mm | iMAE 1/km | iRMSE 1/km | ms median | ms p95 "
            "| adapted | paused | undone | probes/act | lr× |")
    for r in results["results"]:
        md += [f"### {r['data']} — {setting_label(r['setting'])} ({r['frames']} frames × trials)", "", head,
               "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for name, e in r["methods"].items():
            eff = next((x["effective"] for x in entries if x["data"] == r["data"] and x["method"] == name
                        and x["setting"] == r["setting"]), {})
            md.append(f"| {name} | {setting_label(eff)} | {_ms(e, 'mae_mm')} | {_ms(e, 'rmse_mm')} | "
                      f"{_ms(e, 'imae_1km')} | {_ms(e, 'irmse_1km')} | {e['latency_ms']['median']:.1f} | "
                      f"{e['latency_ms']['p95']:.1f} {_safety(e)} |")
        md.append("")
    md += ["adapted / paused / undone: frames of all trials that kept their update, that the monitor paused, that "
           "the guard undid; probes/act: monitor probe frames / actions; lr×: the learning-rate scale the trials "
           "ended at. A row marked *mostly not adapted* reads as close to `none`, not as the method adapting.", ""]
    md += [f"## Best setting per method (lowest {METRIC_LABEL.get(metric, metric)}, mean over all streams)", ""]
    for method, b in best.items():
        md.append(f"- {method}: {setting_label(b['setting'])} → {b['value']:.2f} ({b['latency_ms']:.1f} ms)")
    md.append("")
    plot_frames(entries, best, out / "mae_over_frames.png")
    front = plot_pareto(settings, metric, out / "accuracy_vs_latency.png")
    md += ["![MAE over frames, best settings](mae_over_frames.png)", "",
           "![accuracy vs latency](accuracy_vs_latency.png)", "",
           "Pareto front (latency, error): " + "; ".join(f"{m} ({s})" for m, s in front), ""]
    axes_keys = heatmap or (tuple(swept[:2]) if len(swept) >= 2 else None)
    if axes_keys:
        drawn = plot_heatmaps(settings, axes_keys, metric, out / "heatmap.png")
        md += ([f"![{metric} over {axes_keys[0]} × {axes_keys[1]}](heatmap.png)", ""] if drawn else
               [f"No method is reached by both {axes_keys[0]} and {axes_keys[1]}: no heat map.", ""])
    else:
        md += ["Fewer than two swept parameters: no heat map.", ""]
    if results["failed"]:
        md += ["## Failed cells", ""] + [f"- {f['method']} trial {f['trial']} on {f['data']}: {f['error']}"
                                         for f in results["failed"]] + [""]
    atomic_write_text(out / "report.md", "\n".join(md))
    return out
