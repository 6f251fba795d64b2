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
    corruption: str | None = None  # `NAME:SEVERITY` applied to every frame's image, or None (clean)

    def summary(self) -> dict[str, Any]:
        out = {"data": self.data, "frames": self.frames, "trials": self.trials, "methods": self.methods}
        return {**out, "corrupt": self.corruption} if self.corruption else out


# what the engine's accuracy monitor reports on probe frames (FrameResult.monitor), written beside the true error
MONITOR_KEYS = ("heldout_err_adapted_mm", "heldout_err_source_mm", "heldout_points", "heldout_tiles", "heldout_p",
                "heldout_p_margin", "heldout_worse_share", "monitor_action")


def replay(uri: str, methods: list[MethodSpec], factory: BackendFactory, *, trials: int, height: int, width: int,
           profile: dict[str, Any], progress: bool = True, max_frames: int | None = None,
           trial_ids: list[int] | None = None, corruption: str | None = None,
           corrupt_sparse: bool = False, open_stream: Callable[..., Any] | None = None,
           on_frame: Callable[[int, int, Any, dict[str, FrameResult]], None] | None = None) -> ReplayResult:
    """`trial_ids` runs only those trials of range(trials) (a sweep cell is one trial); None runs them all.
    `corruption` (`NAME:SEVERITY`, adapters/corruptions.py) shifts every frame's image; None: the clean stream.
    `corrupt_sparse` re-samples the sparse input on the corrupted image (else it stays the clean frame's).
    `open_stream(uri, **query)` replaces adapters.open_source (a sweep worker's frame cache); it must give the same
    frames. `on_frame(trial, k, frame, {method: FrameResult})` after each frame (a viewer), None: nothing."""
    from tqdm import tqdm

    from proxytta_edge.adapters import open_source
    from proxytta_edge.adapters.source import require_recorded

    require_recorded(uri, "replay needs a recording with ground truth")
    rows: list[dict[str, Any]] = []
    panel: dict[str, Any] = {}
    n_frames = 0
    stats: dict[str, list[dict]] = {m.name: [] for m in methods}
    for trial in (range(trials) if trial_ids is None else trial_ids):
        shift = {"corrupt": corruption, "corrupt_sparse": int(corrupt_sparse)} if corruption else {}
        source = (open_stream or open_source)(uri, size=f"{height}x{width}", trial=trial, **shift)
        backends = {m.name: factory(m, trial) for m in methods}
        total = len(source) if max_frames is None else min(len(source), max_frames)
        n_frames = total
        panel_at = total - 1
        bar = tqdm(range(total), desc=f"replay trial {trial + 1}/{trials}", disable=not progress, leave=False)
        for k in bar:
            frame = source[k]
            if frame.gt is None:
                from proxytta_edge.adapters.errors import KitError

                raise KitError(f"{uri} frame {frame.index}: no ground truth to evaluate against")
            results = {}
            for name, backend in backends.items():
                res = results[name] = backend.process(frame.rgb, frame.sparse, k)
                m = depth_metrics(res.depth, frame.gt, profile["eval_min"], profile["eval_max"],
                                  profile.get("bottom_crop"))
                monitor = getattr(res, "monitor", None) or {}  # probe frames of engines with a monitor only
                rows.append({"method": name, "corruption": corruption or "clean", "trial": trial, "frame": k,
                             "t": frame.t, **(m or {}), **{key: monitor[key] for key in MONITOR_KEYS if key in monitor},
                             **{f"ms_{s}": v for s, v in res.timings_ms.items()}, "steps": res.steps,
                             **res.losses, "events": ";".join(f"{e.kind}" for e in res.events),
                             "skipped": getattr(res, "skipped", None) or "", "lr_scale": getattr(res, "lr_scale", 1.0)})
                if trial == 0 and k == panel_at:
                    panel.setdefault("depth", {})[name] = res.depth
                    if hasattr(backend, "weights_state"):  # the adapted weights, for the embedding figure
                        panel.setdefault("weights", {})[name] = backend.weights_state()
            if on_frame is not None:
                on_frame(trial, k, frame, results)
            if trial == 0 and k == panel_at:
                panel.update(rgb=frame.rgb, sparse=frame.sparse, gt=frame.gt, frame=k)
        for name, backend in backends.items():
            if hasattr(backend, "stats"):
                stats[name].append(backend.stats.to_dict())
    return ReplayResult(uri, n_frames, trials, summarise(rows, [m.name for m in methods], stats), rows, panel,
                        corruption)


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
            keys = ("nan_steps", "frames_undone", "budget_skipped", "budget_shortened", "restores", "rollbacks",
                    "guard_resets")
            entry["guard"] = {k: int(sum(s.get(k, 0) for s in stats[name])) for k in keys}
        entry["safety"] = safety_counts(mine)
        faith = monitor_faithfulness(rows, name)
        if faith is not None:
            entry["monitor"] = faith
        out[name] = entry
    return out


MOSTLY_PAUSED = 0.5  # a method paused or undone on more than this share of its frames is flagged, never read as adapting


def safety_counts(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """What the guard and the monitor did to one method's frames (all trials): frames adapted (steps kept),
    paused by the monitor, undone by the guard, sparse-skipped; monitor probes and actions; the learning-rate
    scale each trial ended at (mean); `mostly_paused` when more than MOSTLY_PAUSED of the frames were paused,
    `mostly_undone` when more than that share were undone."""
    events = [r.get("events", "").split(";") for r in rows]
    # a frame-undone event on a frame that kept its steps undid the previous frame's update (low-latency mode)
    retro = sum(r["steps"] > 0 and "frame-undone" in ev for r, ev in zip(rows, events))
    last = {}
    for r in rows:
        last[r["trial"]] = r.get("lr_scale", 1.0)
    frames = len(rows)
    paused = sum(r.get("skipped") == "paused" for r in rows)
    undone = sum(ev.count("frame-undone") for ev in events)
    return {"frames": frames, "adapted": sum(r["steps"] > 0 for r in rows) - retro, "paused": paused,
            "undone": undone,
            "sparse_skipped": sum(r.get("skipped") == "sparse-skip" for r in rows),
            "probes": sum("heldout_points" in r for r in rows),
            "actions": sum(ev.count("monitor-reset") + ev.count("monitor-pause") for ev in events),
            "final_lr_scale": float(np.mean(list(last.values()))) if last else 1.0,
            "mostly_paused": frames > 0 and paused > MOSTLY_PAUSED * frames,
            "mostly_undone": frames > 0 and undone > MOSTLY_PAUSED * frames}


def _pearson(x: list[float], y: list[float]) -> float:
    if len(x) < 3 or np.std(x) == 0 or np.std(y) == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


def monitor_faithfulness(rows: list[dict[str, Any]], name: str) -> dict[str, Any] | None:
    """How well the monitor's evidence tracks the truth over the probe frames of one method. Against `none` on the
    same frame and trial (when `none` ran): `r_gain`, Pearson r of the held-out gain (adapted − source, what the
    monitor judges) and the true gain (method − none MAE); `sign_agreement`, the share of probes where the two
    gains have the same sign; `actions`, and `false_alarms`, actions on frames where the method was truly better
    than none. `r_error` (held-out vs true MAE) mostly measures scene difficulty, kept for reference.
    None when the method reported no probes."""
    probes = [r for r in rows if r["method"] == name and "heldout_err_adapted_mm" in r and "mae_mm" in r]
    if not probes:
        return None
    none = {(r["trial"], r["frame"]): r["mae_mm"] for r in rows if r["method"] == "none" and "mae_mm" in r}
    out: dict[str, Any] = {
        "probes": len(probes),
        "heldout_err_adapted_mm": float(np.mean([r["heldout_err_adapted_mm"] for r in probes])),
        "heldout_err_source_mm": float(np.mean([r["heldout_err_source_mm"] for r in probes])),
        "r_error": _pearson([r["heldout_err_adapted_mm"] for r in probes], [r["mae_mm"] for r in probes]),
    }
    paired = [r for r in probes if (r["trial"], r["frame"]) in none]
    if name != "none" and paired:
        held = np.array([r["heldout_err_adapted_mm"] - r["heldout_err_source_mm"] for r in paired])
        true = np.array([r["mae_mm"] - none[(r["trial"], r["frame"])] for r in paired])
        acted = np.array([r.get("monitor_action", 0.0) > 0 for r in paired])
        decided = (held != 0) & (true != 0)
        out.update(r_gain=_pearson(list(held), list(true)),
                   sign_agreement=float(np.mean(np.sign(held[decided]) == np.sign(true[decided])))
                   if decided.any() else float("nan"),
                   actions=int(acted.sum()), false_alarms=int((acted & (true < 0)).sum()))
    return out


@dataclass
class Evaluation:
    """What `replay` reports: the clean stream's run, one run per corruption, and their robustness table (None
    without corruptions)."""
    clean: ReplayResult
    corrupted: dict[str, ReplayResult]
    robustness: dict[str, Any] | None


def evaluate(uri: str, methods: list[MethodSpec], factory: BackendFactory, *, corruptions: list[str] = (),
             corrupt_sparse: bool = False, on_clean_frame: Callable[[int, int, Any, dict[str, FrameResult]], None]
             | None = None, on_run: Callable[[ReplayResult], None] | None = None,
             **replay_options: Any) -> Evaluation:
    """The clean stream, then each corruption (`NAME:SEVERITY`), every method over each, and the RoboDepth-style
    robustness of the methods across them. `on_clean_frame` sees the clean run's frames only (a viewer); `on_run`
    each run as it ends (its table printed while the next one runs); `replay_options` are replay's (trials,
    height, width, profile, progress, max_frames)."""
    def one(corruption: str | None, on_frame: Callable[..., None] | None = None) -> ReplayResult:
        result = replay(uri, methods, factory, corruption=corruption, corrupt_sparse=corrupt_sparse,
                        on_frame=on_frame, **replay_options)
        if on_run is not None:
            on_run(result)
        return result

    clean = one(None, on_clean_frame)
    shifted = {c: one(c) for c in corruptions}
    rob = robustness(clean.methods, {c: r.methods for c, r in shifted.items()}) if shifted else None
    if rob:
        rob["sparse"] = "re-sampled on the corrupted image" if corrupt_sparse else "the clean frame's"
    return Evaluation(clean, shifted, rob)


def robustness(clean: dict[str, Any], corrupted: dict[str, dict[str, Any]], reference: str = "none",
               metric: str = "mae_mm") -> dict[str, Any]:
    """RoboDepth-style robustness per method, from the clean run's `methods` and one `methods` per corruption:

    - CE_c (corruption error) = E_c(method) / E_c(reference) · 100 %, the error under corruption c relative to the
      un-adapted network's error under the same corruption; mCE = the mean of CE_c over the corruptions run
      (100 % = as good as no adaptation; lower is better).
    - RR_c (relative robustness) = E_clean(method) / E_c(method) · 100 %, the share of its clean accuracy a method
      keeps under c (100 % = the corruption costs it nothing); mRR = the mean over the corruptions.

    E is the mean over trials of `metric` (MAE in mm by default). RoboDepth sums over severities 1-5 per family;
    here every `NAME:SEVERITY` run counts as one corruption."""
    if reference not in clean:
        raise ValueError(f"the mCE reference '{reference}' is not among the methods run")
    out: dict[str, Any] = {"reference": reference, "metric": metric, "corruptions": list(corrupted), "methods": {}}
    for name in clean:
        e_clean = clean[name][metric]["mean"]
        ce = {c: 100.0 * res[name][metric]["mean"] / res[reference][metric]["mean"] for c, res in corrupted.items()}
        rr = {c: 100.0 * e_clean / res[name][metric]["mean"] for c, res in corrupted.items()}
        out["methods"][name] = {
            "clean": e_clean, "corrupted": {c: res[name][metric]["mean"] for c, res in corrupted.items()},
            "mean_corrupted": float(np.mean([res[name][metric]["mean"] for res in corrupted.values()])),
            "ce": ce, "rr": rr, "mce": float(np.mean(list(ce.values()))), "mrr": float(np.mean(list(rr.values()))),
        }
    return out


def format_robustness(rob: dict[str, Any]) -> str:
    """Methods × (clean, each corruption, their mean) in the metric's unit, then mCE and mRR in %."""
    conds = rob["corruptions"]
    width = max(9, *(len(c) for c in conds))
    head = f"{'method':<15} {'clean':>{width}} " + " ".join(f"{c:>{width}}" for c in conds) + \
        f" {'mean corr.':>{width + 1}} {'mCE %':>7} {'mRR %':>7}"
    sparse = f"; sparse input {rob['sparse']}" if "sparse" in rob else ""
    lines = [f"robustness ({rob['metric']}; mCE normalised by '{rob['reference']}' under each corruption{sparse})", head,
             "-" * len(head)]
    for name, e in rob["methods"].items():
        lines.append(f"{name:<15} {e['clean']:>{width}.1f} " + " ".join(f"{e['corrupted'][c]:>{width}.1f}" for c in conds)
                     + f" {e['mean_corrupted']:>{width + 1}.1f} {e['mce']:>7.1f} {e['mrr']:>7.1f}")
    return "\n".join(lines)


def format_table(result: ReplayResult) -> str:
    """Accuracy and latency per method, then what the guard and the monitor did (safety_counts): frames adapted,
    paused, undone, probes/actions, the final lr scale; a method paused for most of the stream is flagged."""
    head = (f"{'method':<15} {'MAE mm':>16} {'RMSE mm':>16} {'iMAE 1/km':>14} {'iRMSE 1/km':>14} "
            f"{'ms median':>10} {'ms p95':>8}  {'adapted':>8} {'paused':>7} {'undone':>7} {'probes/act':>10} {'lr×':>6}")
    shift = f", corrupt={result.corruption}" if result.corruption else ""
    lines = [f"{result.data}{shift}: {result.frames} frames × {result.trials} trial(s)", head, "-" * len(head)]
    flagged = []
    for name, e in result.methods.items():
        def ms(k: str) -> str:
            return f"{e[k]['mean']:.1f} ± {e[k]['std']:.1f}"
        line = (f"{name:<15} {ms('mae_mm'):>16} {ms('rmse_mm'):>16} {ms('imae_1km'):>14} {ms('irmse_1km'):>14} "
                f"{e['latency_ms']['median']:>10.1f} {e['latency_ms']['p95']:>8.1f}")
        c = e.get("safety")
        if c and c["frames"] and (c["adapted"] or c["paused"] or c["undone"] or c["probes"]):
            mark = " !" if c["mostly_paused"] or c.get("mostly_undone") else ""
            flagged += [name] if mark else []
            line += (f"  {c['adapted']:>8} {c['paused']:>7} {c['undone']:>7} {c['probes']:>5}/{c['actions']:<4} "
                     f"{c['final_lr_scale']:>6.3g}{mark}")
        lines.append(line)
    lines.append(f"adapted / paused / undone: frames of all trials ({result.frames * result.trials} per method); "
                 "probes/act: monitor probe frames / actions; lr×: the learning-rate scale the trials ended at")
    if flagged:
        lines.append(f"! paused or undone on most of the stream (> {MOSTLY_PAUSED:.0%} of frames): "
                     f"{', '.join(flagged)} mostly did not adapt; read its row as close to `none`, not as the method "
                     "adapting")
    return "\n".join(lines)
