"""`proxytta bench`: the edge runtime beside the pure-torch reference, in one process, on the same frames, size and
threads, alternating frame by frame (and which side goes first) so machine drift hits both alike.

Per method and prediction mode: per-frame latency (median, p95) and stages of both sides, the speed-up
(reference / runtime, medians), the MAE of both on the frames' ground truth, the work per frame counted from the
ONNX graphs (conv and matmul FLOPs) and the runtime's achieved GFLOP/s, the adapt step's share of the machine's
measured peak (a 2048² float32 matmul with the same threads, sampled before and after the rows, the best kept),
and for the headline row the same share paired: the adapt step graph alone and a peak sample in turn, 15 rounds,
the share of the medians (edge_runtime.bench.paired_share_of_peak; the peak of this VM moves by 2× within
minutes, so a ratio of neighbours is the figure to read);
then, from a runtime-only subprocess (no torch reference, no exporter), its peak resident memory and its start-up
time (bundle load → first prediction).

The compiled reference (on by default, `--no-compiled` to skip) is the same torch loop under `torch.compile`
(TorchInductor, export/compiled_reference.py): what a user who wants speed from plain torch tries first. It joins the
frame-by-frame rotation; its compilation runs on one frame before the timed ones and is reported apart.
`--size 240x320,480x640` adds one row per resolution (a fast-variant bundle exported for it into a temp folder when
the bundle is another size): the runtime-only worker's per-frame time, peak RSS and the frame's share of peak.

Between two sides' frames the machine settles for SETTLE_S (untimed): onnxruntime's shared pool keeps a worker
spinning for up to ~60 ms after a run, and torch's OpenMP team spins after its parallel regions, so without the gap
each side's next frame would start on a core the other one still holds.

On a busy small CPU the reference's OpenMP team stalls at its barriers (frames of seconds; the runtime keeps its
torch ops on one thread, so it barely notices): the speed-up is then that of the load, not of the code. The table
says so when the reference's p95 exceeds 3× its median; measure on a quiet machine, or with --threads 1."""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .defaults import DEFAULT_BUNDLE, DEFAULT_MODEL, SAMPLE_STREAM

BENCH_METHODS = ("none", "proxytta-fast", "proxytta")
MODES = ("adapt-then-predict", "low-latency")
HEADLINE = "proxytta-fast/adapt-then-predict"
SETTLE_S = 0.1  # idle between two sides' frames: longer than either side's thread pool spins after its work


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", default=str(DEFAULT_BUNDLE), help="bundle folder (default %(default)s)")
    p.add_argument("--model", default=None, help=f"torch model for the reference (default {DEFAULT_MODEL})")
    p.add_argument("--arch", default=None, help="the network the model folder must hold (edgedc, msgchn or "
                   "package.module:Class; default: what its config.json says)")
    p.add_argument("--data", default=SAMPLE_STREAM, help="frames to run on (default %(default)s)")
    p.add_argument("--frames", type=int, default=12, help="timed frames per method and mode (default %(default)s)")
    p.add_argument("--warmup", type=int, default=2, help="untimed frames first (default %(default)s)")
    p.add_argument("--threads", type=int, default=2, help="threads for both sides (default %(default)s)")
    p.add_argument("--methods", default=",".join(BENCH_METHODS), help="default %(default)s")
    p.add_argument("--modes", default=",".join(MODES), help="default %(default)s ('none' runs one: both are "
                   "the same prediction without adaptation)")
    p.add_argument("--precision", choices=("fp32", "fp16", "int8"), default="fp32",
                   help="the runtime's predict graph (default %(default)s; the reference is float32)")
    p.add_argument("--worker-frames", type=int, default=8, help="frames of the runtime-only memory/start-up "
                   "process (default %(default)s)")
    p.add_argument("--no-compiled", dest="compiled", action="store_false",
                   help="skip the torch.compile reference (its compilation takes minutes on a small CPU)")
    p.add_argument("--compile-backend", default="inductor", help="torch.compile backend of the compiled reference "
                   "(default %(default)s; 'eager' checks the code path without compiling)")
    p.add_argument("--size", default=None, metavar="HxW[,HxW...]",
                   help="also time the runtime at these input sizes (bundles exported for them into a temp folder)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object on the last line")


def _stats(values: list[float]) -> dict[str, float]:
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95))}


def _plan(args: argparse.Namespace, table: dict, variants: list[str]) -> list[tuple[str, str]]:
    from proxytta_edge.adapters.errors import KitError

    todo = []
    for name in [m for m in args.methods.split(",") if m]:
        if name not in table:
            raise KitError(f"--methods: unknown method '{name}' (this bundle's presets: {', '.join(table)})")
        spec = table[name]
        if spec.variant not in variants:
            continue  # the bundle lacks the variant (or the method is torch-only): nothing to compare
        for mode in [m for m in args.modes.split(",") if m]:
            if mode not in MODES:
                raise KitError(f"--modes: unknown mode '{mode}' (choose from {', '.join(MODES)})")
            if not spec.adapts and any(n == name for n, _ in todo):
                continue  # without adaptation both modes are the same encode + predict
            todo.append((name, mode))
    if not todo:
        raise KitError(f"--methods {args.methods}: none of them runs on this bundle's variants ({', '.join(variants)})")
    return todo


def _side(rows: list[dict[str, float]]) -> dict:
    stages = [s for s in rows[0] if s not in ("total", "mae_mm")]
    maes = [r["mae_mm"] for r in rows if np.isfinite(r["mae_mm"])]
    return {"total_ms": _stats([r["total"] for r in rows]),
            "stages_ms": {s: float(np.median([r[s] for r in rows])) for s in stages},
            "mae_mm": float(np.mean(maes)) if maes else None}


def _worker(args: argparse.Namespace, bundle_path: str, method: str, frames_file: str) -> dict:
    """The runtime alone in a fresh interpreter: never imports `export` (the torch reference) nor a data source."""
    from proxytta_edge.adapters.errors import KitError

    cmd = [sys.executable, "-m", "proxytta_edge.edge_runtime.bench", "--bundle", bundle_path, "--method", method,
           "--frames", str(args.worker_frames), "--threads", str(args.threads), "--precision", args.precision,
           "--frames-file", frames_file]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise KitError(f"runtime-only worker ({method}) failed: {last}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from proxytta_edge.adapters import open_source
    from proxytta_edge.adapters.errors import KitError
    from proxytta_edge.edge_runtime.bench import (frame_flops, graph_feeds, matmul_peak_gflops, paired_share_of_peak,
                                                  save_frames)
    from proxytta_edge.edge_runtime.bundle import load_bundle
    from proxytta_edge.edge_runtime.engine import Engine
    from proxytta_edge.edge_runtime.methods import methods_from_manifest
    from proxytta_edge.edge_runtime.metrics import depth_metrics
    from proxytta_edge.export.archs import check_matches_bundle
    from proxytta_edge.export.compiled_reference import CompiledTorchBackend
    from proxytta_edge.export.model import load_model
    from proxytta_edge.export.torch_backend import TorchBackend

    if args.frames < 1 or args.warmup < 0 or args.threads < 1:
        raise KitError("--frames and --threads must be ≥ 1, --warmup ≥ 0")
    torch.set_num_threads(args.threads)
    # the peak is sampled before the timed rows and after them and the best kept: on a shared or throttling machine
    # one short sample can catch a slow moment and inflate every share of it (seen here: 97 to 191 GFLOP/s)
    peaks = [matmul_peak_gflops(args.threads)]
    bundle = load_bundle(args.bundle)
    model, heads = load_model(args.model or DEFAULT_MODEL, args.arch)
    check_matches_bundle(model, bundle.manifest, str(args.model or DEFAULT_MODEL), args.bundle)
    table = methods_from_manifest(bundle.presets)
    todo = _plan(args, table, bundle.variants)
    with open_source(args.data, size=f"{bundle.height}x{bundle.width}") as src:
        n = len(src)
        frames = [src[i % n] for i in range(args.warmup + args.frames)]
    prof = bundle.profile
    predict_role = "predict" if args.precision == "fp32" else f"predict_{args.precision}"
    results: dict[str, dict] = {}
    for name, mode in tqdm(todo, desc="bench", unit="run", leave=False):
        spec = table[name]
        sides = {"reference": TorchBackend(model, heads, spec, mode=mode)}
        compile_s = None
        if args.compiled:
            comp = CompiledTorchBackend(model, heads, spec, mode=mode, backend=args.compile_backend)
            compile_s = comp.warm_up(frames[0].rgb, frames[0].sparse)  # then back to the source state
            sides["compiled"] = comp
        sides["runtime"] = Engine(bundle, spec, mode=mode, threads=args.threads, predict_precision=args.precision)
        rows: dict[str, list[dict[str, float]]] = {side: [] for side in sides}
        order = list(sides)
        for k, f in enumerate(frames):
            for side in order[k % len(order):] + order[:k % len(order)]:  # each side first in turn
                time.sleep(SETTLE_S)
                res = sides[side].process(f.rgb, f.sparse, k)
                if k >= args.warmup:
                    met = depth_metrics(res.depth, f.gt, prof["eval_min"], prof["eval_max"], prof.get("bottom_crop"))
                    rows[side].append({**res.timings_ms, "mae_mm": met["mae_mm"] if met else np.nan})
        entry: dict = {side: _side(rs) for side, rs in rows.items()}
        ref_ms, rt_ms = entry["reference"]["total_ms"]["median"], entry["runtime"]["total_ms"]["median"]
        entry["speedup"] = ref_ms / rt_ms
        mr, mt = entry["reference"]["mae_mm"], entry["runtime"]["mae_mm"]
        entry["mae_rel_diff"] = _rel(mt, mr)
        if args.compiled:
            entry["compile_s"] = compile_s
            entry["speedup_compiled"] = entry["compiled"]["total_ms"]["median"] / rt_ms
            entry["compiled_mae_rel_diff"] = _rel(entry["compiled"]["mae_mm"], mr)
        fl = frame_flops(bundle, spec.variant, spec.inner_iter, spec.uses_proxy, spec.adapts, predict_role,
                         predicts=mode == MODES[0])
        entry["gflop"] = fl
        entry["gflop_per_frame"] = fl["frame_gflop"]
        entry["achieved_gflops"] = fl["frame_gflop"] / (rt_ms / 1000)
        if spec.adapts and spec.inner_iter:
            stages = entry["runtime"]["stages_ms"]
            step_ms = stages["adapt_step"] / spec.inner_iter
            entry["adapt_step_ms"] = step_ms
            entry["adapt_step_gflops"] = fl["adapt_step_gflop"] / (step_ms / 1000)
            if spec.uses_proxy:
                entry["proxy_target_ms"] = stages.get("proxy_target", 0.0)
                entry["proxy_target_share"] = entry["proxy_target_ms"] / rt_ms
            if f"{name}/{mode}" == HEADLINE:
                feeds = graph_feeds(bundle, spec.variant, "adapt_step", frames[0].rgb, frames[0].sparse)
                step = bundle.session(bundle.graph("adapt_step", spec.variant), threads=args.threads)
                entry["adapt_step_paired"] = paired_share_of_peak(step, feeds, fl["adapt_step_gflop"], args.threads,
                                                                  settle_s=SETTLE_S)
        results[f"{name}/{mode}"] = entry

    with tempfile.TemporaryDirectory(prefix="proxytta-bench-") as tmp:
        frames_file = str(Path(tmp) / "frames.safetensors")
        save_frames(frames_file, [(f.rgb, f.sparse) for f in frames[:args.worker_frames]])
        workers = {m: _worker(args, str(bundle.path), m, frames_file) for m in dict.fromkeys(n for n, _ in todo)}
    peaks.append(matmul_peak_gflops(args.threads))
    peak = max(peaks)
    for e in results.values():
        e["achieved_share_of_peak"] = e["achieved_gflops"] / peak
        if "adapt_step_gflops" in e:
            e["adapt_step_share_of_peak"] = e["adapt_step_gflops"] / peak
    sizes = _size_rows(args, bundle, model, heads, todo, peak, workers) if args.size else []
    precisions = _precision_rows(args, bundle, table, frames)
    _print_table(args, bundle, results, workers, peaks, sizes, precisions)
    main = results.get(HEADLINE) or next(iter(results.values()))
    headline_worker = workers.get(HEADLINE.split("/")[0]) or next(iter(workers.values()))
    if args.json:
        out = {"reference_ms": main["reference"]["total_ms"]["median"],
               "runtime_ms": main["runtime"]["total_ms"]["median"], "speedup": main["speedup"],
               "peak_rss_mb": headline_worker["peak_rss_mb"], "startup_ms": headline_worker["startup_ms"],
               "import_ms": headline_worker["import_ms"], "mae_rel_diff": main["mae_rel_diff"], "peak_gflops": peak,
               "peak_gflops_samples": peaks,
               "adapt_step_share_of_peak": main.get("adapt_step_share_of_peak"),
               "adapt_step_paired": main.get("adapt_step_paired"),
               "frame_share_of_peak": main["achieved_share_of_peak"],
               "proxy_target_ms": main.get("proxy_target_ms"), "headline": HEADLINE
               if HEADLINE in results else next(iter(results)), "threads": args.threads,
               "ort_thread_pool": _pool(),
               "size": [bundle.height, bundle.width], "frames": args.frames, "warmup": args.warmup,
               "precision": args.precision, "methods": results, "runtime_only": workers, "sizes": sizes,
               "reduced_precision": precisions}
        if args.compiled:
            out.update(compiled_reference_ms=main["compiled"]["total_ms"]["median"],
                       speedup_compiled=main["speedup_compiled"], compile_s=main["compile_s"],
                       compile_backend=args.compile_backend)
        print(json.dumps(out))
    return 0


def _pool() -> str:
    """Which onnxruntime thread pool the runtime ran on: "shared" (the console's default) or "per session"."""
    from proxytta_edge.edge_runtime.bundle import shared_thread_pool

    return "shared" if shared_thread_pool() else "per session"


def _rel(value: float | None, ref: float | None) -> float | None:
    return abs(value - ref) / ref if ref and value is not None else None


def _parse_sizes(text: str) -> list[tuple[int, int]]:
    from proxytta_edge.adapters.errors import KitError

    sizes = []
    for item in [t for t in text.split(",") if t]:
        try:
            h, w = (int(v) for v in item.lower().split("x"))
        except ValueError:
            raise KitError(f"--size {text}: '{item}' is not HxW (e.g. 240x320)") from None
        if h <= 0 or w <= 0 or h % 16 or w % 16:
            raise KitError(f"--size {item}: height and width must be positive multiples of 16")
        sizes.append((h, w))
    return sizes


def _precision_rows(args: argparse.Namespace, bundle, table: dict, frames: list) -> dict[str, dict]:
    """Each reduced-precision predict graph of the bundle against float32, alternating per frame on the bench
    frames (encode + predict, no adaptation): frame and predict ms, the speed-up per frame (encode computes part of
    the float32 predict's work, export/hoist.py, so the frame is the fair unit), the MAE change on the frames'
    ground truth, and the change export measured on its parity frames."""
    from proxytta_edge.edge_runtime.engine import Engine
    from proxytta_edge.edge_runtime.metrics import depth_metrics

    graphs = bundle.manifest["variants"].get("fast", {}).get("graphs", {})
    kinds = [k for k in ("fp16", "int8") if f"predict_{k}" in graphs]
    if not kinds or "none" not in table:
        return {}
    prof, out = bundle.profile, {}
    for kind in kinds:
        engines = {p: Engine(bundle, table["none"], threads=args.threads, predict_precision=p) for p in ("fp32", kind)}
        rows: dict[str, list[tuple[float, float]]] = {p: [] for p in engines}
        for k, f in enumerate(frames):
            for p in list(engines) if k % 2 == 0 else list(engines)[::-1]:
                res = engines[p].process(f.rgb, f.sparse, k)
                if k >= args.warmup:
                    met = depth_metrics(res.depth, f.gt, prof["eval_min"], prof["eval_max"], prof.get("bottom_crop"))
                    rows[p].append((res.timings_ms["predict"], met["mae_mm"] if met else np.nan,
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


def _size_rows(args: argparse.Namespace, bundle, model, heads, todo: list[tuple[str, str]], peak: float,
               workers: dict) -> list[dict]:
    """Per input size: the runtime-only worker (headline method) on the data at that size; a fast-variant bundle is
    exported into a temp folder for every size the bundle is not."""
    from proxytta_edge.adapters import open_source
    from proxytta_edge.edge_runtime.bench import frame_flops, save_frames
    from proxytta_edge.edge_runtime.bundle import load_bundle, require_verified
    from proxytta_edge.edge_runtime.methods import methods_from_manifest
    from proxytta_edge.export.bundle_writer import export_bundle

    method = HEADLINE.split("/")[0] if any(n == HEADLINE.split("/")[0] for n, _ in todo) else todo[0][0]
    rows = []
    with tempfile.TemporaryDirectory(prefix="proxytta-bench-size-") as tmp:
        for h, w in _parse_sizes(args.size):
            if (h, w) == (bundle.height, bundle.width):
                b, exported_s = bundle, None
            else:
                t = time.perf_counter()
                out = Path(tmp) / f"b{h}x{w}"
                res = export_bundle(model, heads, h, w, out, variants=("fast",), parity_uri=args.data, progress=False)
                b, exported_s = require_verified(load_bundle(res.path)), time.perf_counter() - t
            with open_source(args.data, size=f"{h}x{w}") as src:
                n = len(src)
                frames = [src[i % n] for i in range(args.worker_frames)]
            frames_file = str(Path(tmp) / f"frames{h}x{w}.safetensors")
            save_frames(frames_file, [(f.rgb, f.sparse) for f in frames])
            wk = workers.get(method) if b is bundle else None
            wk = wk or _worker(args, str(b.path), method, frames_file)
            spec = methods_from_manifest(b.presets)[method]
            fl = frame_flops(b, spec.variant, spec.inner_iter, spec.uses_proxy, spec.adapts)
            ms = wk["frame_ms"]
            rows.append({"height": h, "width": w, "method": method, "frame_ms": ms, "peak_rss_mb": wk["peak_rss_mb"],
                         "startup_ms": wk["startup_ms"], "gflop_per_frame": fl["frame_gflop"],
                         "share_of_peak": fl["frame_gflop"] / (ms / 1000) / peak if ms else None,
                         "export_s": exported_s})
    return rows


def _print_table(args: argparse.Namespace, bundle, results: dict, workers: dict, peaks: list[float],
                 sizes: list[dict], precisions: dict[str, dict]) -> None:
    compiled = args.compiled
    sides = "reference, compiled reference and runtime" if compiled else "reference and runtime"
    print(f"{bundle.path} at {bundle.height}×{bundle.width}, {args.threads} threads, {args.frames} timed frames "
          f"(+{args.warmup} warm-up) per row, {sides} in turn per frame; runtime predict {args.precision}, "
          f"onnxruntime thread pool {_pool()}")
    comp_head = f" {'compiled ms':>15} {'vs comp':>7}" if compiled else ""
    head = (f"{'method/mode':<34} {'reference ms':>15}{comp_head} {'runtime ms':>15} {'speed-up':>8} {'MAE ref':>8} "
            f"{'MAE rt':>8} {'ΔMAE':>6} {'GFLOP':>6} {'GFLOP/s':>7}")
    print(head)
    print("-" * len(head))
    ms = lambda side: f"{side['total_ms']['median']:>7.1f} /{side['total_ms']['p95']:>6.1f}"  # noqa: E731
    for key, e in results.items():
        r, t = e["reference"], e["runtime"]
        mae = lambda v: f"{v:8.1f}" if v is not None else f"{'-':>8}"  # noqa: E731
        diff = f"{100 * e['mae_rel_diff']:5.2f}%" if e["mae_rel_diff"] is not None else f"{'-':>6}"
        comp = f" {ms(e['compiled'])} {e['speedup_compiled']:>6.2f}×" if compiled else ""
        print(f"{key:<34} {ms(r)}{comp} {ms(t)} {e['speedup']:>7.2f}× "
              f"{mae(r['mae_mm'])} {mae(t['mae_mm'])} {diff} {e['gflop_per_frame']:>6.2f} "
              f"{e['achieved_gflops']:>7.1f}")
    print("(ms: median / p95 per frame; speed-up: reference / runtime" + (", vs comp: compiled reference / runtime"
          if compiled else "") + "; MAE in mm on the frames' ground truth; GFLOP: conv + matmul work per frame "
          "from the ONNX graphs; GFLOP/s: achieved by the runtime)")
    if compiled:
        print(f"compiled reference (torch.compile, backend {args.compile_backend}, warm-up excluded): compilation "
              + ", ".join(f"{k.split('/')[0]} {e['compile_s']:.0f} s" for k, e in results.items()
                          if e.get("compile_s") is not None)
              + "; MAE vs eager " + ", ".join(f"{100 * e['compiled_mae_rel_diff']:.2f} %" for e in results.values()
                                               if e.get("compiled_mae_rel_diff") is not None))
    stalled = [k for k, e in results.items()
               if e["reference"]["total_ms"]["p95"] > 3 * e["reference"]["total_ms"]["median"]]
    if stalled:
        print(f"note: the reference's p95 exceeds 3× its median in {', '.join(stalled)}: the machine is busy (torch's "
              "OpenMP threads stall); these speed-ups measure the load: rerun on a quiet machine or with --threads 1")
    print("stages, median ms per frame:")
    for key, e in results.items():
        for side in ("reference", "runtime"):
            st = e[side]["stages_ms"]
            if st:
                print(f"  {key:<34} {side:<9} " + ", ".join(f"{s} {v:.1f}" for s, v in st.items()))
    peak = max(peaks)
    samples = ", ".join(f"{p:.1f}" for p in peaks)
    print(f"adapt step (runtime, per step; machine peak {peak:.1f} GFLOP/s, float32 matmul, {args.threads} threads, "
          f"best of samples before and after the rows: {samples}):")
    for key, e in results.items():
        if "adapt_step_ms" in e:
            print(f"  {key:<34} {e['adapt_step_ms']:.1f} ms, {e['gflop']['adapt_step_gflop']:.2f} GFLOP, "
                  f"{e['adapt_step_gflops']:.1f} GFLOP/s = {100 * e['adapt_step_share_of_peak']:.0f} % of peak; "
                  f"whole frame {100 * e['achieved_share_of_peak']:.0f} %")
        if "adapt_step_paired" in e:
            pr = e["adapt_step_paired"]
            print(f"  {key:<34} paired: the graph alone and a matmul sample in turn, {pr['rounds']} rounds: "
                  f"{pr['graph_ms_median']:.1f} ms at a {pr['peak_gflops_median']:.0f} GFLOP/s peak, "
                  f"{100 * pr['share']:.0f} % of peak (rounds {100 * pr['share_min']:.0f}–"
                  f"{100 * pr['share_max']:.0f} %)")
    proxy = [(k, e) for k, e in results.items() if "proxy_target_ms" in e]
    if proxy:
        print("proxy target (layer on the stored null feature + proxy_target graph, every inner step):")
        for key, e in proxy:
            print(f"  {key:<34} {e['proxy_target_ms']:.1f} ms per frame = {100 * e['proxy_target_share']:.1f} % "
                  f"of the frame ({e['gflop']['proxy_target_gflop']:.2f} GFLOP per step)")
    print("runtime-only process (no torch reference, no exporter):")
    for m, w in workers.items():
        print(f"  {m:<16} peak RSS {w['peak_rss_mb']:.0f} MB, start-up (bundle load → first prediction) "
              f"{w['startup_ms']:.0f} ms (+{w['import_ms']:.0f} ms imports), frame {w['frame_ms'] or 0:.1f} ms")
    if sizes:
        print(f"per input size (runtime-only process, {sizes[0]['method']}, adapt-then-predict):")
        print(f"  {'size':<9} {'frame ms':>9} {'GFLOP':>7} {'share of peak':>13} {'peak RSS MB':>11}")
        for r in sizes:
            share = f"{100 * r['share_of_peak']:.0f} %" if r["share_of_peak"] is not None else "-"
            print(f"  {r['height']}×{r['width']:<5} {r['frame_ms'] or 0:>9.1f} {r['gflop_per_frame']:>7.2f} "
                  f"{share:>13} {r['peak_rss_mb']:>11.0f}")
    if precisions:
        print("reduced-precision predict graphs (against float32, alternating per frame; no adaptation):")
        for kind, r in precisions.items():
            rel = f"{100 * r['mae_rel_change']:+.2f} %" if r["mae_rel_change"] is not None else "n/a"
            exp = (f"; at export {100 * r['export_rel_change']:+.2f} % on {r['export_data']}"
                   if r["export_rel_change"] is not None else "")
            print(f"  {kind:<5} frame {r['frame_ms']:.1f} ms vs {r['frame_ms_fp32']:.1f} ms = {r['speedup']:.2f}× "
                  f"(predict {r['predict_ms']:.1f} vs {r['predict_ms_fp32']:.1f}), MAE {rel} on these frames{exp}")
