"""The console table of `proxytta bench`, drawn from the object `runner.run_bench` returns (the
same one `bench --json` prints), so the table and the JSON never disagree."""
from __future__ import annotations

from typing import Any


def _ms(side: dict[str, Any]) -> str:
    t = side["total_ms"]
    return f"{t['median']:>7.1f} /{t['mean']:>6.1f} /{t['p95']:>6.1f}"


def _mae(v: float | None) -> str:
    return f"{v:8.1f}" if v is not None else f"{'-':>8}"


def format_bench(r: dict[str, Any]) -> str:
    results, compiled = r["methods"], "compiled_reference_ms" in r
    sides = "reference, compiled reference, runtime and monitored runtime" if compiled else \
        "reference, runtime and monitored runtime"
    lines = [f"{r['bundle']} at {r['size'][0]}×{r['size'][1]}, {r['threads']} threads, {r['frames']} timed frames "
             f"(+{r['warmup']} warm-up) per row, {sides} in turn per frame; runtime predict {r['precision']}, "
             f"onnxruntime thread pool {r['ort_thread_pool']}; the runtime column runs with the monitor off"]
    comp_head = f" {'compiled ms':>22} {'vs comp':>7}" if compiled else ""
    head = (f"{'method/mode':<34} {'reference ms':>22}{comp_head} {'runtime ms':>22} {'speed-up':>8} "
            f"{'MAE ref':>8} {'MAE rt':>8} {'ΔMAE':>6} {'GFLOP':>6} {'GFLOP/s':>7}")
    lines += [head, "-" * len(head)]
    for key, e in results.items():
        diff = f"{100 * e['mae_rel_diff']:5.2f}%" if e["mae_rel_diff"] is not None else f"{'-':>6}"
        comp = f" {_ms(e['compiled'])} {e['speedup_compiled']:>6.2f}×" if compiled else ""
        lines.append(f"{key:<34} {_ms(e['reference'])}{comp} {_ms(e['runtime'])} {e['speedup']:>7.2f}× "
                     f"{_mae(e['reference']['mae_mm'])} {_mae(e['runtime']['mae_mm'])} {diff} "
                     f"{e['gflop_per_frame']:>6.2f} {e['achieved_gflops']:>7.1f}")
    lines.append("(ms: median / mean / p95 per frame; speed-up: reference / runtime medians"
                 + (", vs comp: compiled reference / runtime" if compiled else "")
                 + "; MAE in mm on the frames' ground truth; GFLOP: conv + matmul work per frame from the ONNX "
                 "graphs; GFLOP/s: achieved by the runtime)")
    if compiled:
        lines.append(f"compiled reference (torch.compile, backend {r.get('compile_backend')}, warm-up excluded): "
                     "compilation " + ", ".join(f"{k.split('/')[0]} {e['compile_s']:.0f} s" for k, e in results.items()
                                                if e.get("compile_s") is not None)
                     + "; MAE vs eager " + ", ".join(f"{100 * e['compiled_mae_rel_diff']:.2f} %"
                                                     for e in results.values()
                                                     if e.get("compiled_mae_rel_diff") is not None))
    stalled = [k for k, e in results.items()
               if e["reference"]["total_ms"]["p95"] > 3 * e["reference"]["total_ms"]["median"]]
    if stalled:
        lines.append(f"note: the reference's p95 exceeds 3× its median in {', '.join(stalled)}: the machine is busy "
                     "(torch's OpenMP threads stall); these speed-ups measure the load: rerun on a quiet machine or "
                     "with --threads 1")
    monitored = [(k, e["monitor"]) for k, e in results.items() if e.get("monitor")]
    if monitored:
        lines.append("accuracy monitor (the runtime with it on, timed in the same rotation):")
        for key, m in monitored:
            probe = (f"its stage {m['probe_stage_ms_mean']:.1f} ms on each of {m['probes']} probe frame(s)"
                     if m["probes"] else f"no probe frame among the timed ones (probes start at frame "
                     f"{m['first_probe_frame']})")
            lines.append(f"  {key:<34} frame {m['frame_ms']['median']:.1f} / {m['frame_ms']['mean']:.1f} ms "
                         f"(median / mean), {m['cost_ms_per_frame']:+.1f} ms a frame on average; {probe}")
    par = r.get("parity")
    if par:
        share = par["max_diff_share_of_move"]
        fig = (f"engine − reference at most {100 * share:.2f} % of the move (worst {par['worst_tensor']})"
               if share is not None else "no tensor moved")
        mae = (f"; MAE ref {par['mae_mm_reference']:.1f}, rt {par['mae_mm_runtime']:.1f} mm"
               if par["mae_mm_reference"] is not None else "")
        lines.append(f"parity at lr {par['lr']:g} ({par['method']}, {par['frames']} frames × {par['inner_iter']} "
                     f"steps, monitor and guard off): {par['tensors_moved']} tensors moved, up to {par['max_move']:.2e} from "
                     f"the source; {fig}{mae}")
    lines.append("stages, median ms per frame:")
    for key, e in results.items():
        for side in ("reference", "runtime"):
            st = e[side]["stages_ms"]
            if st:
                lines.append(f"  {key:<34} {side:<9} " + ", ".join(f"{s} {v:.1f}" for s, v in st.items()))
    samples = ", ".join(f"{p:.1f}" for p in r["peak_gflops_samples"])
    lines.append(f"adapt step (runtime, per step; machine peak {r['peak_gflops']:.1f} GFLOP/s, float32 matmul, "
                 f"{r['threads']} threads, best of samples before and after the rows: {samples}):")
    for key, e in results.items():
        if "adapt_step_ms" in e:
            lines.append(f"  {key:<34} {e['adapt_step_ms']:.1f} ms, {e['gflop']['adapt_step_gflop']:.2f} GFLOP, "
                         f"{e['adapt_step_gflops']:.1f} GFLOP/s = {100 * e['adapt_step_share_of_peak']:.0f} % of "
                         f"peak; whole frame {100 * e['achieved_share_of_peak']:.0f} %")
        if "adapt_step_paired" in e:
            pr = e["adapt_step_paired"]
            lines.append(f"  {key:<34} paired: the graph alone and a matmul sample in turn, {pr['rounds']} rounds: "
                         f"{pr['graph_ms_median']:.1f} ms at a {pr['peak_gflops_median']:.0f} GFLOP/s peak, "
                         f"{100 * pr['share']:.0f} % of peak (rounds {100 * pr['share_min']:.0f}–"
                         f"{100 * pr['share_max']:.0f} %)")
    proxy = [(k, e) for k, e in results.items() if "proxy_target_ms" in e]
    if proxy:
        lines.append("proxy target (layer on the stored null feature + proxy_target graph, every inner step):")
        lines += [f"  {k:<34} {e['proxy_target_ms']:.1f} ms per frame = {100 * e['proxy_target_share']:.1f} % of "
                  f"the frame ({e['gflop']['proxy_target_gflop']:.2f} GFLOP per step)" for k, e in proxy]
    lines.append("runtime-only process (no torch reference, no exporter):")
    for m, w in r["runtime_only"].items():
        lines.append(f"  {m:<16} peak RSS {w['peak_rss_mb']:.0f} MB, start-up (bundle load → first prediction) "
                     f"{w['startup_ms']:.0f} ms (+{w['import_ms']:.0f} ms imports), frame {w['frame_ms'] or 0:.1f} ms")
    if r["sizes"]:
        lines.append(f"per input size (runtime-only process, {r['sizes'][0]['method']}, adapt-then-predict):")
        lines.append(f"  {'size':<9} {'frame ms':>9} {'GFLOP':>7} {'share of peak':>13} {'peak RSS MB':>11}")
        for s in r["sizes"]:
            share = f"{100 * s['share_of_peak']:.0f} %" if s["share_of_peak"] is not None else "-"
            lines.append(f"  {s['height']}×{s['width']:<5} {s['frame_ms'] or 0:>9.1f} {s['gflop_per_frame']:>7.2f} "
                         f"{share:>13} {s['peak_rss_mb']:>11.0f}")
    if r["reduced_precision"]:
        lines.append("reduced-precision predict graphs (against float32, alternating per frame; no adaptation):")
        for kind, p in r["reduced_precision"].items():
            rel = f"{100 * p['mae_rel_change']:+.2f} %" if p["mae_rel_change"] is not None else "n/a"
            exp = (f"; at export {100 * p['export_rel_change']:+.2f} % on {p['export_data']}"
                   if p["export_rel_change"] is not None else "")
            lines.append(f"  {kind:<5} frame {p['frame_ms']:.1f} ms vs {p['frame_ms_fp32']:.1f} ms = "
                         f"{p['speedup']:.2f}× (predict {p['predict_ms']:.1f} vs {p['predict_ms_fp32']:.1f}), "
                         f"MAE {rel} on these frames{exp}")
    return "\n".join(lines)
