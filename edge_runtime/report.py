"""The replay report folder: report.md, results.json, frames.csv, error_over_frames.png, panel.png; with
`--corruptions` the robustness table (mCE, mRR); with an accuracy monitor monitor.png (held-out vs true error);
with proxy embeddings (export/embeddings.py) embeddings.png, their t-SNE (the paper's Supp. F)."""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from proxytta_edge.adapters.atomic import atomic_path, atomic_write_text

from .replay import MONITOR_KEYS, ReplayResult, format_robustness, format_table


def write_report(result: ReplayResult, out_dir: str | Path, context: dict[str, Any],
                 corrupted: dict[str, ReplayResult] | None = None, robustness: dict[str, Any] | None = None,
                 embeddings: dict[str, Any] | None = None) -> Path:
    """`result` is the clean run; `corrupted` the same methods per `NAME:SEVERITY`, `robustness` their mCE/mRR
    (replay.robustness), `embeddings` the proxy vectors of the panel frame (export/embeddings.py)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    corrupted = corrupted or {}
    summary: dict[str, Any] = {**result.summary(), "context": context}
    if corrupted:
        summary["corruptions"] = {c: r.summary() for c, r in corrupted.items()}
    if robustness:
        summary["robustness"] = robustness
    if embeddings:
        summary["embedding"] = {k: v for k, v in embeddings.items() if k != "sets"}
    atomic_write_text(out / "results.json", json.dumps(summary, indent=2))
    _write_csv(result.rows + [r for res in corrupted.values() for r in res.rows], out / "frames.csv")
    _plot_errors(result, out / "error_over_frames.png")
    if result.panel:
        _plot_panel(result.panel, out / "panel.png", context.get("eval_max", 5.0))
    md = ["# Replay report", "", f"Command: `{context.get('command', '')}`", "",
          f"Bundle `{context.get('bundle')}`, backend `{context.get('backend')}`, mode `{context.get('mode')}`, "
          f"threads {context.get('threads')}.", "", "```", format_table(result), "```", "",
          "Per-stage latency (median ms):", ""]
    for name, e in result.methods.items():
        md.append(f"- {name}: " + ", ".join(f"{k} {v:.1f}" for k, v in e["stages_ms"].items()))
    if corrupted:
        md += ["", "## Under corruptions", "", "```", *(format_table(r) + "\n" for r in corrupted.values()), "```"]
    if robustness:
        md += ["", "```", format_robustness(robustness), "```", "",
               "CE = MAE under the corruption / MAE of `none` under the same corruption; mCE its mean over the "
               "corruptions (100 % = no better than not adapting). RR = clean MAE / MAE under the corruption, "
               "mRR its mean (100 % = the corruption costs the method nothing)."]
    md += ["", "![error over frames](error_over_frames.png)", "", "![qualitative panel](panel.png)"]
    md += _monitor_section(result, out / "monitor.png")
    md += _embedding_section(embeddings, out / "embeddings.png")
    md += ["", "Per-frame figures: `frames.csv`; everything above as JSON: `results.json`.", ""]
    atomic_write_text(out / "report.md", "\n".join(md))
    return out


def _monitor_section(result: ReplayResult, path: Path) -> list[str]:
    """The accuracy monitor's faithfulness: per method, the held-out error of probe frames against the true error
    (plot), and their correlation over frames (replay.monitor_faithfulness)."""
    watched = {n: e["monitor"] for n, e in result.methods.items() if e.get("monitor")}
    if not watched:
        return []
    _plot_monitor(result, list(watched), path)
    md = ["", "## Accuracy monitor (held-out tiles of sparse points) against the true error", "",
          "| method | probe frames | held-out MAE adapted / source mm | r(held-out gain, true gain) | sign agreement "
          "| actions (on truly better frames) |", "|---|---|---|---|---|---|"]
    for n, f in watched.items():
        def fig(key: str, fmt: str) -> str:
            return format(f[key], fmt) if key in f and np.isfinite(f[key]) else "—"
        acts = f"{f['actions']} ({f['false_alarms']})" if "actions" in f else "—"
        md.append(f"| {n} | {f['probes']} | {f['heldout_err_adapted_mm']:.1f} / {f['heldout_err_source_mm']:.1f} "
                  f"| {fig('r_gain', '.2f')} | {fig('sign_agreement', '.0%')} | {acts} |")
    return md + ["", "Over probe frames (all trials): gain = the weights a probe frame carried in − source, on the "
                     "held-out tiles its steps never saw, against method − none in true MAE on the same frame; sign agreement = the share of probes where both gains "
                     "have the same sign. What the monitor did to each method's frames is in the table's "
                     "adapted / paused / undone / probes/act / lr× columns.", "", "![monitor](monitor.png)"]


def _plot_monitor(result: ReplayResult, names: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_s) = plt.subplots(1, 2, figsize=(11, 4))
    for name in names:
        probes = [r for r in result.rows if r["method"] == name and MONITOR_KEYS[0] in r and "mae_mm" in r]
        frames = sorted({r["frame"] for r in probes})
        held = [np.mean([r[MONITOR_KEYS[0]] for r in probes if r["frame"] == f]) for f in frames]
        true = [np.mean([r["mae_mm"] for r in probes if r["frame"] == f]) for f in frames]
        line = ax_t.plot(frames, true, label=f"{name} true MAE")[0]
        ax_t.plot(frames, held, "--", color=line.get_color(), label=f"{name} held-out")
        ax_s.scatter([r["mae_mm"] for r in probes], [r[MONITOR_KEYS[0]] for r in probes], s=12, label=name)
    ax_t.set_xlabel("frame (probe frames, mean over trials)")
    ax_t.set_ylabel("mm")
    ax_t.legend(fontsize=7)
    ax_s.set_xlabel("true MAE on the frame (mm)")
    ax_s.set_ylabel("held-out tiles' sparse-point MAE (mm)")
    ax_s.legend(fontsize=7)
    for ax in (ax_t, ax_s):
        ax.grid(alpha=0.3)
    fig.suptitle(f"accuracy monitor vs ground truth: {result.data}", fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def _embedding_section(emb: dict[str, Any] | None, path: Path) -> list[str]:
    if not emb:
        return []
    if "skipped" in emb:
        return ["", f"Proxy-embedding figure not drawn: {emb['skipped']}."]
    _plot_embeddings(emb, path)
    return ["", "## Proxy embeddings (t-SNE, the paper's Supp. F)", "",
            f"{emb['pixels']} pixels of frame {emb['frame']}: q = g'(e(I,z)) and p = h(g(e(I0,z))) with the source "
            f"adaptation layer (before) and the one `{emb['method']}` ended the stream with (adapted); one t-SNE of "
            f"all four sets. Mean cosine q·p over every pixel: {emb['cos_before']:.3f} before, "
            f"{emb['cos_after']:.3f} adapted.", "", "![proxy embeddings](embeddings.png)"]


def tsne_2d(sets: dict[str, np.ndarray], seed: int = 0) -> dict[str, np.ndarray]:
    """One joint t-SNE of every set (so distances across sets mean something), split back per set."""
    from sklearn.manifold import TSNE

    names = list(sets)
    x = np.concatenate([sets[n] for n in names]).astype(np.float64)
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)  # the loss is a cosine: compare directions
    y = TSNE(n_components=2, perplexity=min(30.0, (len(x) - 1) / 3), init="pca", random_state=seed).fit_transform(x)
    out, start = {}, 0
    for n in names:
        out[n] = y[start : start + len(sets[n])]
        start += len(sets[n])
    return out


def _plot_embeddings(emb: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = tsne_2d(emb["sets"])
    colours = {"(I,z)": "tab:blue", "(I0,z)": "tab:orange"}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6), sharex=True, sharey=True)
    for ax, when in zip(axes, ("before", "adapted")):
        other = "adapted" if when == "before" else "before"
        for key in ("(I,z)", "(I0,z)"):
            ax.scatter(*pts[f"{key} {other}"].T, s=4, color="lightgrey")
        for key in ("(I,z)", "(I0,z)"):
            ax.scatter(*pts[f"{key} {when}"].T, s=6, color=colours[key], label=f"{key} {when}")
        ax.set_title(f"{'before adaptation' if when == 'before' else 'after adaptation (' + emb['method'] + ')'}",
                     fontsize=9)
        ax.legend(fontsize=7, markerscale=2)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"proxy embeddings, frame {emb['frame']}, {emb['pixels']} pixels (grey: the other panel's)",
                 fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def _write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def _plot_errors(result: ReplayResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    for name in result.methods:
        frames = sorted({r["frame"] for r in result.rows if r["method"] == name})
        mae = [np.nanmean([r.get("mae_mm", np.nan) for r in result.rows if r["method"] == name and r["frame"] == f])
               for f in frames]
        ax.plot(frames, mae, label=name)
    ax.set_xlabel("frame")
    ax.set_ylabel("MAE (mm), mean over trials")
    ax.set_title(result.data, fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def _plot_panel(panel: dict[str, Any], path: Path, vmax: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    depths = panel["depth"]
    before = depths.get("none", next(iter(depths.values())))
    adapted = [n for n in depths if n != "none"]
    after_name = adapted[-1] if adapted else "none"
    after = depths[after_name]
    gt = panel["gt"]
    err = np.where(gt > 0, np.abs(after - gt), 0.0)
    sparse_vis = panel["sparse"].copy()
    import cv2

    sparse_vis = cv2.dilate(sparse_vis, np.ones((3, 3), np.uint8))
    tiles = [("RGB", panel["rgb"], None), ("sparse input", np.ma.masked_equal(sparse_vis, 0), "turbo"),
             ("before adaptation (none)", before, "turbo"), (f"after ({after_name})", after, "turbo"),
             ("ground truth", np.ma.masked_equal(gt, 0), "turbo"), (f"|error| {after_name}", err, "magma")]
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.4))
    for ax, (title, img, cmap) in zip(axes.flat, tiles):
        if cmap is None:
            ax.imshow(img)
        else:
            im = ax.imshow(img, cmap=cmap, vmin=0, vmax=vmax if cmap == "turbo" else max(0.5, float(err.max())))
            fig.colorbar(im, ax=ax, fraction=0.035)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.suptitle(f"frame {panel['frame']} (metres)", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
