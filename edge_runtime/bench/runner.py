"""`proxytta bench`: the edge runtime beside the pure-torch reference, in one process, on the same frames, size and
threads, frame by frame with each side first in turn, so machine drift hits both alike.

Per method and prediction mode: per-frame latency (median, mean, p95) and stages of every side, the speed-up
(reference / runtime, medians), the MAE of each side on the frames' ground truth, the work per frame counted from
the ONNX graphs and the runtime's achieved GFLOP/s, the adapt step's share of the machine's measured peak (sampled
before and after the rows, the best kept) and, for the headline row, the same share paired (the graph and a peak
sample in turn: on a VM whose peak moves by 2× within minutes a ratio of neighbours is the figure to read).

The runtime of the like-for-like row runs with the accuracy monitor off, as the reference has none; a fourth side,
the runtime with the monitor on (the default of `replay` and `run`), is timed in the same rotation, so the monitor's
own cost is reported apart: per frame, and its stage on the probe frames. A parity row adapts the headline method
on a few frames at a learning rate that visibly moves the weights (default 1e-2; the shipped presets' 2e-5 barely
move them, so an MAE match there proves little) and compares the engine's adapted tensors with the reference's.

The torch side is injected (`References`, implemented by export/timed_reference.py): edge_runtime never imports
`export`. The runtime-only subprocess (worker.py) gives peak memory and start-up.

Between two sides' frames the machine settles for `settle_s` (untimed): onnxruntime's shared pool keeps a worker
spinning for up to ~60 ms after a run, and torch's OpenMP team spins after its parallel regions, so without the gap
each side's next frame would start on a core the other one still holds."""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from proxytta_edge.adapters import open_source
from proxytta_edge.adapters.errors import KitError

from ..bundle import Bundle, check_input_size, load_bundle, require_verified, shared_thread_pool
from ..engine import Engine
from ..guard import GuardConfig
from ..methods import MethodSpec, methods_from_manifest
from ..metrics import depth_metrics
from ..monitor import MonitorConfig
from .flops import frame_flops, graph_feeds, matmul_peak_gflops, paired_share_of_peak
from .worker import save_frames

MODES = ("adapt-then-predict", "low-latency")
HEADLINE = "proxytta-fast/adapt-then-predict"
MONITOR_OFF = MonitorConfig(every=0)


class References(Protocol):
    """The torch side: the reference sides of one row, a reference's adapted tensors, a bundle for another size."""

    def sides(self, spec: MethodSpec, mode: str, rgb: np.ndarray, sparse: np.ndarray
              ) -> tuple[dict[str, Any], float | None]: ...

    def weights(self, backend: Any) -> dict[str, Any]: ...

    def export_for_size(self, height: int, width: int, out: Path, parity_uri: str) -> Path: ...


@dataclass(frozen=True)
class BenchOptions:
    data: str
    methods: tuple[str, ...]
    modes: tuple[str, ...]
    frames: int = 12
    warmup: int = 2
    threads: int = 2
    precision: str = "fp32"
    worker_frames: int = 8
    sizes: tuple[tuple[int, int], ...] = ()
    settle_s: float = 0.1
    parity_lr: float = 1e-2
    parity_frames: int = 3


def stats(values: list[float]) -> dict[str, float]:
    return {"median": float(np.median(values)), "mean": float(np.mean(values)),
            "p95": float(np.percentile(values, 95))}


def parse_sizes(text: str) -> tuple[tuple[int, int], ...]:
    sizes = []
    for item in [t for t in text.split(",") if t]:
        try:
            h, w = (int(v) for v in item.lower().split("x"))
        except ValueError:
            raise KitError(f"--size {text}: '{item}' is not HxW (e.g. 240x320)") from None
        check_input_size(h, w, f"--size {item}")
        sizes.append((h, w))
    return tuple(sizes)


def plan(opts: BenchOptions, table: dict[str, MethodSpec], variants: list[str]) -> list[tuple[str, str]]:
    todo: list[tuple[str, str]] = []
    for name in opts.methods:
        if name not in table:
            raise KitError(f"--methods: unknown method '{name}' (this bundle's presets: {', '.join(table)})")
        if table[name].variant not in variants:
            continue  # the bundle lacks the variant (or the method is torch-only): nothing to compare
        for mode in opts.modes:
            if mode not in MODES:
                raise KitError(f"--modes: unknown mode '{mode}' (choose from {', '.join(MODES)})")
            if not table[name].adapts and any(n == name for n, _ in todo):
                continue  # without adaptation both modes are the same encode + predict
            todo.append((name, mode))
    if not todo:
        raise KitError(f"--methods {','.join(opts.methods)}: none of them runs on this bundle's variants "
                       f"({', '.join(variants)})")
    return todo


def _metrics(bundle: Bundle, depth: np.ndarray, gt: np.ndarray | None) -> float:
    prof = bundle.profile
    met = depth_metrics(depth, gt, prof["eval_min"], prof["eval_max"], prof.get("bottom_crop"))
    return met["mae_mm"] if met else np.nan


def _side(rows: list[dict[str, float]]) -> dict[str, Any]:
    stages = [s for s in rows[0] if s not in ("total", "mae_mm", "probe")]
    maes = [r["mae_mm"] for r in rows if np.isfinite(r["mae_mm"])]
    return {"total_ms": stats([r["total"] for r in rows]),
            "stages_ms": {s: float(np.median([r[s] for r in rows])) for s in stages},
            "mae_mm": float(np.mean(maes)) if maes else None}


def _rel(value: float | None, ref: float | None) -> float | None:
    return abs(value - ref) / ref if ref and value is not None else None


def _monitor_cost(rows: list[dict[str, float]], unmonitored_mean: float) -> dict[str, Any]:
    probes = [r for r in rows if r["probe"]]
    return {"frame_ms": stats([r["total"] for r in rows]), "probes": len(probes),
            "cost_ms_per_frame": float(np.mean([r["total"] for r in rows])) - unmonitored_mean,
            "probe_stage_ms_mean": float(np.mean([r.get("monitor", 0.0) for r in probes])) if probes else None,
            "first_probe_frame": MonitorConfig().first}


def _row(opts: BenchOptions, bundle: Bundle, refs: References, spec: MethodSpec, mode: str, frames: list,
         predict_role: str) -> dict[str, Any]:
    sides, compile_s = refs.sides(spec, mode, frames[0].rgb, frames[0].sparse)
    sides["runtime"] = Engine(bundle, spec, mode=mode, threads=opts.threads, predict_precision=opts.precision,
                              monitor=MONITOR_OFF)
    if spec.adapts:  # the default configuration of replay and run, timed beside it
        sides["monitored"] = Engine(bundle, spec, mode=mode, threads=opts.threads, predict_precision=opts.precision)
    rows: dict[str, list[dict[str, float]]] = {side: [] for side in sides}
    order = list(sides)
    for k, f in enumerate(frames):
        for side in order[k % len(order):] + order[:k % len(order)]:  # each side first in turn
            time.sleep(opts.settle_s)
            res = sides[side].process(f.rgb, f.sparse, k)
            if k >= opts.warmup:
                rows[side].append({**res.timings_ms, "mae_mm": _metrics(bundle, res.depth, f.gt),
                                   "probe": getattr(res, "monitor", None) is not None})
    monitored = rows.pop("monitored", None)
    entry: dict[str, Any] = {side: _side(rs) for side, rs in rows.items()}
    ref_ms, rt_ms = entry["reference"]["total_ms"]["median"], entry["runtime"]["total_ms"]["median"]
    entry["speedup"] = ref_ms / rt_ms
    entry["mae_rel_diff"] = _rel(entry["runtime"]["mae_mm"], entry["reference"]["mae_mm"])
    if "compiled" in entry:
        entry["compile_s"] = compile_s
        entry["speedup_compiled"] = entry["compiled"]["total_ms"]["median"] / rt_ms
        entry["compiled_mae_rel_diff"] = _rel(entry["compiled"]["mae_mm"], entry["reference"]["mae_mm"])
    if monitored:
        entry["monitor"] = _monitor_cost(monitored, entry["runtime"]["total_ms"]["mean"])
    fl = frame_flops(bundle, spec.variant, spec.inner_iter, spec.uses_proxy, spec.adapts, predict_role,
                     predicts=mode == MODES[0])
    entry.update(gflop=fl, gflop_per_frame=fl["frame_gflop"], achieved_gflops=fl["frame_gflop"] / (rt_ms / 1000))
    if spec.adapts and spec.inner_iter:
        stages = entry["runtime"]["stages_ms"]
        step_ms = stages["adapt_step"] / spec.inner_iter
        entry["adapt_step_ms"] = step_ms
        entry["adapt_step_gflops"] = fl["adapt_step_gflop"] / (step_ms / 1000)
        if spec.uses_proxy:
            entry["proxy_target_ms"] = stages.get("proxy_target", 0.0)
            entry["proxy_target_share"] = entry["proxy_target_ms"] / rt_ms
        if f"{spec.name}/{mode}" == HEADLINE:
            feeds = graph_feeds(bundle, spec.variant, "adapt_step", frames[0].rgb, frames[0].sparse)
            step = bundle.session(bundle.graph("adapt_step", spec.variant), threads=opts.threads)
            entry["adapt_step_paired"] = paired_share_of_peak(step, feeds, fl["adapt_step_gflop"], opts.threads,
                                                              settle_s=opts.settle_s)
    return entry


def parity(opts: BenchOptions, bundle: Bundle, refs: References, spec: MethodSpec, frames: list) -> dict[str, Any]:
    """Engine and eager reference adapt `spec` at `opts.parity_lr` on the same frames, the engine's monitor and
    guard off (the reference has neither: at this rate the guard may rightly undo a frame the reference keeps);
    their adapted tensors compared: the largest engine − reference difference as a share of how far the reference
    moved that tensor from the source (the worst tensor), beside the MAE of both."""
    spec = replace(spec, lr=opts.parity_lr)
    eng = Engine(bundle, spec, threads=opts.threads, monitor=MONITOR_OFF, guard=GuardConfig(enabled=False))
    source = {k: v.clone() for k, v in eng.weights_state().items()}
    ref = refs.sides(replace(spec), MODES[0], frames[0].rgb, frames[0].sparse)[0]["reference"]
    maes: dict[str, list[float]] = {"reference": [], "runtime": []}
    for k, f in enumerate(frames[:opts.parity_frames]):
        maes["runtime"].append(_metrics(bundle, eng.process(f.rgb, f.sparse, k).depth, f.gt))
        maes["reference"].append(_metrics(bundle, ref.process(f.rgb, f.sparse, k).depth, f.gt))
    ours, theirs = eng.weights_state(), refs.weights(ref)
    worst, worst_key, moved_max, moved = 0.0, None, 0.0, 0
    for key, src in source.items():
        if key not in theirs or not key.startswith(("adapter.", "bn.")):
            continue
        move = float((theirs[key] - src).abs().max())
        if move == 0.0:
            continue  # a tensor the method does not update
        moved += 1
        moved_max = max(moved_max, move)
        share = float((ours[key] - theirs[key]).abs().max()) / move
        if share >= worst:
            worst, worst_key = share, key
    mae = {side: float(np.nanmean(v)) if np.isfinite(v).any() else None for side, v in maes.items()}
    return {"method": spec.name, "lr": spec.lr, "frames": min(opts.parity_frames, len(frames)),
            "inner_iter": spec.inner_iter, "tensors_moved": moved, "max_move": moved_max,
            "max_diff_share_of_move": worst if moved else None, "worst_tensor": worst_key,
            "mae_mm_reference": mae["reference"], "mae_mm_runtime": mae["runtime"],
            "mae_rel_diff": _rel(mae["runtime"], mae["reference"])}


def _worker(opts: BenchOptions, bundle_path: str, method: str, frames_file: str) -> dict[str, Any]:
    """The runtime alone in a fresh interpreter: never imports `export` (the torch reference) nor a data source."""
    cmd = [sys.executable, "-m", "proxytta_edge.edge_runtime.bench.worker", "--bundle", bundle_path, "--method", method,
           "--frames", str(opts.worker_frames), "--threads", str(opts.threads), "--precision", opts.precision,
           "--frames-file", frames_file]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise KitError(f"runtime-only worker ({method}) failed: {last}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _precision_rows(opts: BenchOptions, bundle: Bundle, table: dict[str, MethodSpec], frames: list
                    ) -> dict[str, dict[str, Any]]:
    """Each reduced-precision predict graph against float32, alternating per frame (encode + predict, no
    adaptation): frame and predict ms, the speed-up per frame (encode computes part of the float32 predict's work,
    so the frame is the fair unit), the MAE change on these frames and the one export measured."""
    graphs = bundle.manifest["variants"].get("fast", {}).get("graphs", {})
    kinds = [k for k in ("fp16", "int8") if f"predict_{k}" in graphs]
    if not kinds or "none" not in table:
        return {}
    out = {}
    for kind in kinds:
        engines = {p: Engine(bundle, table["none"], threads=opts.threads, predict_precision=p) for p in ("fp32", kind)}
        rows: dict[str, list[tuple[float, float, float]]] = {p: [] for p in engines}
        for k, f in enumerate(frames):
            for p in list(engines) if k % 2 == 0 else list(engines)[::-1]:
                res = engines[p].process(f.rgb, f.sparse, k)
                if k >= opts.warmup:
                    rows[p].append((res.timings_ms["predict"], _metrics(bundle, res.depth, f.gt),
                                    res.timings_ms["total"]))
        ms = {p: float(np.median([r[0] for r in rs])) for p, rs in rows.items()}
        frame = {p: float(np.median([r[2] for r in rs])) for p, rs in rows.items()}
        mae = {p: float(np.nanmean([r[1] for r in rs])) if any(np.isfinite(r[1]) for r in rs) else None
               for p, rs in rows.items()}
        export_fig = bundle.manifest.get("reduced_precision", {}).get(kind, {})
        out[kind] = {"predict_ms": ms[kind], "predict_ms_fp32": ms["fp32"], "frame_ms": frame[kind],
                     "frame_ms_fp32": frame["fp32"], "speedup": frame["fp32"] / frame[kind],
                     "mae_mm": mae[kind], "mae_mm_fp32": mae["fp32"],
                     "mae_rel_change": (mae[kind] - mae["fp32"]) / mae["fp32"] if mae[kind] and mae["fp32"] else None,
                     "export_rel_change": export_fig.get("rel_change"), "export_data": export_fig.get("data")}
    return out


def _size_rows(opts: BenchOptions, bundle: Bundle, refs: References, method: str, peak: float,
               workers: dict[str, dict]) -> list[dict[str, Any]]:
    """Per input size: the runtime-only worker on the data at that size (a fast-variant bundle exported into a temp
    folder for every size the bundle is not)."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="proxytta-bench-size-") as tmp:
        for h, w in opts.sizes:
            if (h, w) == (bundle.height, bundle.width):
                b, exported_s = bundle, None
            else:
                t = time.perf_counter()
                path = refs.export_for_size(h, w, Path(tmp) / f"b{h}x{w}", opts.data)
                # a temporary bundle that failed its checks is refused, never timed
                b, exported_s = require_verified(load_bundle(path)), time.perf_counter() - t
            with open_source(opts.data, size=f"{h}x{w}") as src:
                frames = [src[i % len(src)] for i in range(opts.worker_frames)]
            frames_file = str(Path(tmp) / f"frames{h}x{w}.safetensors")
            save_frames(frames_file, [(f.rgb, f.sparse) for f in frames])
            wk = (workers.get(method) if b is bundle else None) or _worker(opts, str(b.path), method, frames_file)
            spec = methods_from_manifest(b.presets)[method]
            fl = frame_flops(b, spec.variant, spec.inner_iter, spec.uses_proxy, spec.adapts)
            ms = wk["frame_ms"]
            rows.append({"height": h, "width": w, "method": method, "frame_ms": ms, "peak_rss_mb": wk["peak_rss_mb"],
                         "startup_ms": wk["startup_ms"], "gflop_per_frame": fl["frame_gflop"],
                         "share_of_peak": fl["frame_gflop"] / (ms / 1000) / peak if ms else None,
                         "export_s": exported_s})
    return rows


def run_bench(opts: BenchOptions, bundle: Bundle, refs: References) -> dict[str, Any]:
    """Every row, the parity row, the runtime-only workers, sizes and reduced precision: the object `bench --json`
    prints (its headline figures at the top level, the rest under `methods`, `parity`, `runtime_only`, ...)."""
    if opts.frames < 1 or opts.warmup < 0 or opts.threads < 1:
        raise KitError("--frames and --threads must be ≥ 1, --warmup ≥ 0")
    import torch

    torch.set_num_threads(opts.threads)
    # the peak is sampled before and after the rows and the best kept: one short sample on a shared or throttling
    # machine can catch a slow moment and inflate every share of it
    peaks = [matmul_peak_gflops(opts.threads)]
    table = methods_from_manifest(bundle.presets)
    todo = plan(opts, table, bundle.variants)
    with open_source(opts.data, size=f"{bundle.height}x{bundle.width}") as src:
        frames = [src[i % len(src)] for i in range(opts.warmup + opts.frames)]
    predict_role = "predict" if opts.precision == "fp32" else f"predict_{opts.precision}"
    from tqdm import tqdm

    results = {f"{name}/{mode}": _row(opts, bundle, refs, table[name], mode, frames, predict_role)
               for name, mode in tqdm(todo, desc="bench", unit="run", leave=False)}
    adapting = [n for n, _ in todo if table[n].adapts]
    par_name = HEADLINE.split("/")[0] if HEADLINE.split("/")[0] in adapting else (adapting or [None])[0]
    par = parity(opts, bundle, refs, table[par_name], frames) if par_name else None
    with tempfile.TemporaryDirectory(prefix="proxytta-bench-") as tmp:
        frames_file = str(Path(tmp) / "frames.safetensors")
        save_frames(frames_file, [(f.rgb, f.sparse) for f in frames[:opts.worker_frames]])
        workers = {m: _worker(opts, str(bundle.path), m, frames_file) for m in dict.fromkeys(n for n, _ in todo)}
    peaks.append(matmul_peak_gflops(opts.threads))
    peak = max(peaks)
    for e in results.values():
        e["achieved_share_of_peak"] = e["achieved_gflops"] / peak
        if "adapt_step_gflops" in e:
            e["adapt_step_share_of_peak"] = e["adapt_step_gflops"] / peak
    head_method = HEADLINE.split("/")[0] if any(n == HEADLINE.split("/")[0] for n, _ in todo) else todo[0][0]
    sizes = _size_rows(opts, bundle, refs, head_method, peak, workers) if opts.sizes else []
    headline = HEADLINE if HEADLINE in results else next(iter(results))
    main, worker = results[headline], workers.get(headline.split("/")[0]) or next(iter(workers.values()))
    out = {"reference_ms": main["reference"]["total_ms"]["median"],
           "reference_ms_mean": main["reference"]["total_ms"]["mean"],
           "runtime_ms": main["runtime"]["total_ms"]["median"], "runtime_ms_mean": main["runtime"]["total_ms"]["mean"],
           "speedup": main["speedup"], "peak_rss_mb": worker["peak_rss_mb"], "startup_ms": worker["startup_ms"],
           "import_ms": worker["import_ms"], "mae_rel_diff": main["mae_rel_diff"], "peak_gflops": peak,
           "peak_gflops_samples": peaks, "adapt_step_share_of_peak": main.get("adapt_step_share_of_peak"),
           "adapt_step_paired": main.get("adapt_step_paired"), "frame_share_of_peak": main["achieved_share_of_peak"],
           "proxy_target_ms": main.get("proxy_target_ms"), "monitor": main.get("monitor"), "parity": par,
           "headline": headline, "threads": opts.threads,
           "ort_thread_pool": "shared" if shared_thread_pool() else "per session",
           "size": [bundle.height, bundle.width], "frames": opts.frames, "warmup": opts.warmup,
           "precision": opts.precision, "bundle": str(bundle.path), "methods": results, "runtime_only": workers,
           "sizes": sizes, "reduced_precision": _precision_rows(opts, bundle, table, frames)}
    if "compiled" in main:
        out.update(compiled_reference_ms=main["compiled"]["total_ms"]["median"],
                   speedup_compiled=main["speedup_compiled"], compile_s=main["compile_s"],
                   compile_backend=getattr(refs, "compile_backend", None))
    return out
