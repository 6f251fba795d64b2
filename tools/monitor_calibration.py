"""The accuracy monitor's test against ground truth: one method observed (the monitor probes and judges but never
acts, MonitorConfig(act=False)) beside `none`, and per probe the per-point held-out errors; then, for each window
and level, how often the sign test would act, how often that agrees with the true sign (method − none MAE on the
same frames), and its false alarms (acting where the method was truly better), with the gain correlation and the
sign agreement of the held-out gain. The figures in docs/SAFETY.md come from it.

    python tools/monitor_calibration.py --methods proxytta-fast --lr 0.1 \
        --data tum:../shared/data/real/tum_fr1_rpy_late --trials 3 [--out points.json]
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
from proxytta_edge.edge_runtime.monitor import MonitorConfig, sign_test_worse  # noqa: E402
from proxytta_edge.edge_runtime.replay import replay  # noqa: E402


def observe(bundle_dir: str, method: str, lr: float, data: str, trials: int) -> tuple[dict, list[dict]]:
    """(replay rows of `none` and the method, the per-probe point errors of the observed monitor)."""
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
                 profile=m["profile"], progress=False)
    return {"methods": res.methods, "rows": res.rows}, points


def analyse(rows: list[dict], points: list[dict], method: str) -> list[str]:
    none = {(r["trial"], r["frame"]): r["mae_mm"] for r in rows if r["method"] == "none"}
    mine = {(r["trial"], r["frame"]): r["mae_mm"] for r in rows if r["method"] == method}
    true = np.array([mine[(p["trial"], p["frame"])] - none[(p["trial"], p["frame"])] for p in points])
    held = np.array([np.mean(p["ea"]) - np.mean(p["es"]) for p in points])
    out = [f"{method}: {len(points)} probes, {np.mean([len(p['ea']) for p in points]):.0f} held-out points each, truly "
           f"better than none on {np.mean(true < 0):.0%}; r(held-out gain, true gain) {np.corrcoef(held, true)[0, 1]:.2f}, "
           f"sign agreement {np.mean(np.sign(held) == np.sign(true)):.0%}"]
    for window in (1, 2, 3):
        ps, tr = [], []
        for t in sorted({p["trial"] for p in points}):
            seq = [p for p in points if p["trial"] == t]
            for i in range(window - 1, len(seq)):
                w = seq[i + 1 - window:i + 1]
                ps.append(sign_test_worse(np.concatenate([x["ea"] for x in w]), np.concatenate([x["es"] for x in w]))[0])
                tr.append(np.mean([mine[(x["trial"], x["frame"])] - none[(x["trial"], x["frame"])] for x in w]))
        ps_a, tr_a = np.array(ps), np.array(tr)
        out.append(f"  window {window} ({len(ps)} windows): " + "; ".join(
            f"level {a:g}: acts on {np.mean(ps_a < a):.0%}, decision = true sign on {np.mean((ps_a < a) == (tr_a > 0)):.0%}, "
            f"false alarms {int(np.sum((ps_a < a) & (tr_a < 0)))}" for a in (0.05, 0.01, 0.001)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default=str(Path(__file__).resolve().parents[1] / "bundles" / "default"))
    ap.add_argument("--methods", required=True, help="the one method to observe")
    ap.add_argument("--lr", type=float, required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--out", default=None, help="also write rows and points as JSON here")
    a = ap.parse_args()
    res, points = observe(a.bundle, a.methods, a.lr, a.data, a.trials)
    if a.out:
        Path(a.out).write_text(json.dumps({**res, "points": points}))
    print("\n".join(analyse(res["rows"], points, a.methods)))


if __name__ == "__main__":
    main()
