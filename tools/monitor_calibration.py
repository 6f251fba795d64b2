"""The accuracy monitor's test against ground truth, on a stream with a known truth: one method observed (the
monitor probes and judges but never acts, MonitorConfig(act=False)) beside `none`, the per-tile held-out errors
of every probe recorded; then, for windows of consecutive probes, the test's decision (act = "adapted is worse")
against the truth (the method's MAE relative to `none`'s on the same probe frames):

- recall on windows truly worse by more than 2 %;
- false alarms on truly helpful windows (the method better than `none`) and on tied ones (within ±2 %);
- balanced accuracy (mean of the recall on harmful windows and the share of the others left alone) beside the
  never-act baseline (0.5);
- the level on correlated errors: windows drawn at random from the truly tied probes (frame within ±1 %;
  shuffled across the stream and the trials), where the real spatial correlation of the errors stays in every
  probe; the share the test acts on, against its nominal level.

The figures in docs/SAFETY.md come from it.

    python tools/monitor_calibration.py --bundle bundles/mobilenet-dc --methods lz-lsm --lr 2e-3 \\
        --data "7scenes:../shared/data/real/sevenscenes_redkitchen?frames=460:500" --trials 3 [--corruption fog:3]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from proxytta_edge.edge_runtime.bundle import load_bundle  # noqa: E402
from proxytta_edge.edge_runtime.engine import Engine  # noqa: E402
from proxytta_edge.edge_runtime.methods import methods_from_manifest  # noqa: E402
from proxytta_edge.edge_runtime.monitor import MonitorConfig, log_ratio_worse  # noqa: E402
from proxytta_edge.edge_runtime.replay import replay  # noqa: E402

HARMFUL, TIED, TIED_FRAME = 0.02, 0.02, 0.01  # relative to none's MAE


def observe(bundle_dir: str, method: str, lr: float | None, data: str, trials: int, corruption: str | None,
            frames: int | None) -> tuple[list[dict], list[dict]]:
    """(replay rows of `none` and the method, per probe the per-tile errors of the observing monitor)."""
    b = load_bundle(bundle_dir)
    table = methods_from_manifest(b.presets, b.manifest["profile"]["name"])
    specs = [table["none"], table[method].with_overrides(lr=lr)]
    points: list[dict] = []

    def factory(spec, trial):
        eng = Engine(b, spec, threads=1, monitor=MonitorConfig(act=False))
        record = eng.monitor.record

        def logged(ea, es, index):
            points.append({"trial": trial, "frame": index, "ea": ea.tolist(), "es": es.tolist()})
            return record(ea, es, index)

        eng.monitor.record = logged
        return eng

    m = b.manifest
    res = replay(data, specs, factory, trials=trials, height=m["input"]["height"], width=m["input"]["width"],
                 profile=m["profile"], progress=False, corruption=corruption, max_frames=frames)
    return res.rows, points


def _decide(window: list[dict], level: float) -> bool:
    ea = np.concatenate([w["ea"] for w in window])
    es = np.concatenate([w["es"] for w in window])
    return ea.size >= MonitorConfig().min_tiles and log_ratio_worse(ea, es)[0] < level


def analyse(rows: list[dict], points: list[dict], method: str, windows=(1, 2, 3), levels=(0.05, 0.01, 0.001),
            shuffles: int = 2000, seed: int = 0) -> dict:
    """The calibration figures (see the module docstring) per window and level."""
    none = {(r["trial"], r["frame"]): r["mae_mm"] for r in rows if r["method"] == "none"}
    mine = {(r["trial"], r["frame"]): r["mae_mm"] for r in rows if r["method"] == method}
    for p in points:
        key = (p["trial"], p["frame"])
        p["gain"] = (mine[key] - none[key]) / none[key]
    out: dict = {"method": method, "probes": len(points),
                 "tiles_per_probe": float(np.mean([len(p["ea"]) for p in points])) if points else 0.0,
                 "frames_truly_better": float(np.mean([p["gain"] < 0 for p in points])) if points else 0.0,
                 "windows": {}}
    rng = np.random.default_rng(seed)
    tied = [p for p in points if abs(p["gain"]) <= TIED_FRAME]
    for w in windows:
        wins = []
        for t in sorted({p["trial"] for p in points}):
            seq = [p for p in points if p["trial"] == t]
            wins += [seq[i + 1 - w:i + 1] for i in range(w - 1, len(seq))]
        gains = np.array([np.mean([x["gain"] for x in win]) for win in wins])
        entry = {"n": len(wins), "harmful": int((gains > HARMFUL).sum()), "helpful": int((gains < 0).sum()),
                 "tied": int((np.abs(gains) <= TIED).sum()), "tied_probes": len(tied), "levels": {}}
        for level in levels:
            acts = np.array([_decide(win, level) for win in wins], bool)
            harm, help_, tie = gains > HARMFUL, gains < 0, np.abs(gains) <= TIED
            recall = float(acts[harm].mean()) if harm.any() else float("nan")
            keep = float((~acts[~harm]).mean()) if (~harm).any() else float("nan")
            shuffled = [_decide([tied[i] for i in rng.choice(len(tied), w, replace=False)], level)
                        for _ in range(shuffles)] if len(tied) >= w else []
            entry["levels"][str(level)] = {
                "acts": float(acts.mean()) if acts.size else float("nan"), "recall_harmful": recall,
                "false_alarms_helpful": float(acts[help_].mean()) if help_.any() else float("nan"),
                "false_alarms_tied": float(acts[tie].mean()) if tie.any() else float("nan"),
                "balanced_accuracy": float(np.nanmean([recall, keep])), "never_act_balanced_accuracy": 0.5,
                "level_on_shuffled_tied": float(np.mean(shuffled)) if shuffled else float("nan")}
        out["windows"][str(w)] = entry
    return out


def format_report(res: dict) -> list[str]:
    lines = [f"{res['method']}: {res['probes']} probes, {res['tiles_per_probe']:.1f} held-out tiles each, truly "
             f"better than none on {res['frames_truly_better']:.0%} of the probe frames"]
    for w, e in res["windows"].items():
        lines.append(f"  window {w}: {e['n']} windows ({e['harmful']} harmful > {HARMFUL:.0%}, {e['helpful']} helpful, "
                     f"{e['tied']} tied within ±{TIED:.0%}; {e['tied_probes']} tied probes within ±{TIED_FRAME:.0%})")
        for level, f in e["levels"].items():
            lines.append(f"    level {level}: acts {f['acts']:.0%}, recall on harmful {f['recall_harmful']:.0%}, false "
                         f"alarms helpful {f['false_alarms_helpful']:.0%} / tied {f['false_alarms_tied']:.0%}, "
                         f"balanced accuracy {f['balanced_accuracy']:.2f} (never act 0.50), level on shuffled tied "
                         f"probes {f['level_on_shuffled_tied']:.1%}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default=str(Path(__file__).resolve().parents[1] / "bundles" / "default"))
    ap.add_argument("--methods", required=True, help="the one method to observe")
    ap.add_argument("--lr", type=float, default=None, help="default: the bundle's preset")
    ap.add_argument("--data", default=None, help="the stream (required unless --from)")
    ap.add_argument("--corruption", default=None, help="NAME:SEVERITY applied to every frame (a shifted stream)")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--out", default=None, help="also write rows, points and figures as JSON here")
    ap.add_argument("--from", dest="saved", nargs="+", default=None, help="judge the observations earlier --out "
                    "files saved (no replay); several are pooled, each file's trials kept apart")
    a = ap.parse_args()
    if a.saved:
        rows, points = [], []
        for i, path in enumerate(a.saved):
            saved = json.loads(Path(path).read_text())
            rows += [{**r, "trial": (i, r["trial"])} for r in saved["rows"]]
            points += [{**p, "trial": (i, p["trial"])} for p in saved["points"]]
    else:
        rows, points = observe(a.bundle, a.methods, a.lr, a.data, a.trials, a.corruption, a.frames)
    res = analyse(rows, points, a.methods)
    if a.out:
        Path(a.out).write_text(json.dumps({"rows": rows, "points": points, "figures": res}))
    print("\n".join(format_report(res)))


if __name__ == "__main__":
    main()
