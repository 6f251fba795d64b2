"""Replay evaluation: every method over the same recorded stream, in time order, for several trials.

All methods of a trial run in lockstep over one pass of the source (frame k goes to every method before
frame k+1 is read), which is the same as one pass per method, reads and samples each frame once, and lets
machine drift hit all methods alike. Each method starts from the source weights in every trial; trials
differ by the sparse sampler's seed (`trial=` on the URI) and the seed of methods with augmentations."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from .engine import FrameResult
from .methods import MethodSpec
from .metrics import METRICS, depth_metrics


class Backend(Protocol):
    def process(self, rgb: np.ndarray, sparse: np.ndarray, index: int | None = None) -> FrameResult: ...


BackendFactory = Callable[[MethodSpec, int], Backend]


@dataclass
class ReplayResult:
    data: str
    frames: int
    trials: int
    methods: dict[str, dict[str, Any]]
    rows: list[dict[str, Any]] = field(default_factory=list)  # one per method × trial × frame
    panel: dict[str, Any] = field(default_factory=dict)  # arrays of one frame for the qualitative panel

    def summary(self) -> dict[str, Any]:
        return {"data": self.data, "frames": self.frames, "trials": self.trials, "methods": self.methods}


def replay(uri: str, methods: list[MethodSpec], factory: BackendFactory, *, trials: int, height: int, width: int,
           profile: dict[str, Any], progress: bool = True, max_frames: int | None = None,
           trial_ids: list[int] | None = None) -> ReplayResult:
    """`trial_ids` runs only those trials of range(trials) (a sweep cell is one trial); None runs them all."""
    from tqdm import tqdm

    from adapters import open_source

    rows: list[dict[str, Any]] = []
    panel: dict[str, Any] = {}
    n_frames = 0
    stats: dict[str, list[dict]] = {m.name: [] for m in methods}
    for trial in (range(trials) if trial_ids is None else trial_ids):
        source = open_source(uri, size=f"{height}x{width}", trial=trial)
        backends = {m.name: factory(m, trial) for m in methods}
        total = len(source) if max_frames is None else min(len(source), max_frames)
        n_frames = total
        panel_at = total - 1
        bar = tqdm(range(total), desc=f"replay trial {trial + 1}/{trials}", disable=not progress, leave=False)
        for k in bar:
            frame = source[k]
            if frame.gt is None:
                from adapters.errors import KitError

                raise KitError(f"{uri} frame {frame.index}: no ground truth to evaluate against")
            for name, backend in backends.items():
                res = backend.process(frame.rgb, frame.sparse, k)
                m = depth_metrics(res.depth, frame.gt, profile["eval_min"], profile["eval_max"],
                                  profile.get("bottom_crop"))
                rows.append({"method": name, "trial": trial, "frame": k, "t": frame.t, **(m or {}),
                             **{f"ms_{s}": v for s, v in res.timings_ms.items()}, "steps": res.steps,
                             **res.losses, "events": ";".join(f"{e.kind}" for e in res.events)})
                if trial == 0 and k == panel_at:
                    panel.setdefault("depth", {})[name] = res.depth
            if trial == 0 and k == panel_at:
                panel.update(rgb=frame.rgb, sparse=frame.sparse, gt=frame.gt, frame=k)
        for name, backend in backends.items():
            if hasattr(backend, "stats"):
                stats[name].append(backend.stats.to_dict())
    return ReplayResult(uri, n_frames, trials, summarise(rows, [m.name for m in methods], stats), rows, panel)


def summarise(rows: list[dict[str, Any]], names: list[str], stats: dict[str, list[dict]] | None = None) -> dict[str, Any]:
    """Per method: each metric's mean ± std over trials (of the per-trial frame means); latency median/p95
    over all frames, and per stage."""
    out: dict[str, Any] = {}
    for name in names:
        mine = [r for r in rows if r["method"] == name]
        entry: dict[str, Any] = {}
        for metric in METRICS:
            per_trial = [np.mean([r[metric] for r in mine if r["trial"] == t and metric in r])
                         for t in sorted({r["trial"] for r in mine})]
            per_trial = [v for v in per_trial if np.isfinite(v)]
            entry[metric] = {"mean": float(np.mean(per_trial)) if per_trial else float("nan"),
                             "std": float(np.std(per_trial)) if per_trial else float("nan")}
        lat = np.array([r["ms_total"] for r in mine])
        entry["latency_ms"] = {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95))}
        stages = sorted({k[3:] for r in mine for k in r if k.startswith("ms_") and k != "ms_total"})
        entry["stages_ms"] = {s: float(np.median([r.get(f"ms_{s}", 0.0) for r in mine])) for s in stages}
        if stats and stats.get(name):
            keys = ("nan_steps", "budget_skipped", "budget_shortened", "restores")
            entry["guard"] = {k: int(sum(s[k] for s in stats[name])) for k in keys}
        out[name] = entry
    return out


def format_table(result: ReplayResult) -> str:
    head = (f"{'method':<15} {'MAE mm':>16} {'RMSE mm':>16} {'iMAE 1/km':>14} {'iRMSE 1/km':>14} "
            f"{'ms median':>10} {'ms p95':>8}")
    lines = [f"{result.data}: {result.frames} frames × {result.trials} trial(s)", head, "-" * len(head)]
    for name, e in result.methods.items():
        def ms(k: str) -> str:
            return f"{e[k]['mean']:.1f} ± {e[k]['std']:.1f}"
        lines.append(f"{name:<15} {ms('mae_mm'):>16} {ms('rmse_mm'):>16} {ms('imae_1km'):>14} {ms('irmse_1km'):>14} "
                     f"{e['latency_ms']['median']:>10.1f} {e['latency_ms']['p95']:>8.1f}")
    return "\n".join(lines)
