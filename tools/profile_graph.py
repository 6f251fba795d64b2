"""Per-operator profile of one bundle graph in onnxruntime (its built-in profiler, SessionOptions.enable_profiling),
on the inputs a real frame gives it, with the engine's session settings.

    python tools/profile_graph.py --bundle bundles/default --graph adapt_step [--variant fast] [--runs 20]
        [--threads 2] [--data URI] [--opt-level all|extended|basic|disable] [--top 15] [--json]

Prints the graph's median run time and the top op types and nodes by their share of the summed kernel time
(onnxruntime runs one node at a time here: one inter-op thread), so a graph rewrite can be judged by its effect."""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np


from proxytta_edge.edge_runtime.bench.flops import graph_feeds
from proxytta_edge.edge_runtime.bundle import load_bundle

from common import OPT_LEVELS, frame_for


def profile(path: Path, feeds: dict[str, np.ndarray], runs: int, threads: int, opt_level: str) -> dict:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = getattr(ort.GraphOptimizationLevel, OPT_LEVELS[opt_level])
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.log_severity_level = 3
    with tempfile.TemporaryDirectory(prefix="proxytta-prof-") as tmp:
        opts.enable_profiling = True
        opts.profile_file_prefix = os.path.join(tmp, "ort")
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        sess.run(None, feeds)  # warm-up
        times = []
        for _ in range(runs):
            t = time.perf_counter()
            sess.run(None, feeds)
            times.append((time.perf_counter() - t) * 1000)
        events = json.loads(Path(sess.end_profiling()).read_text())
    by_op: dict[str, float] = defaultdict(float)
    by_node: dict[str, list] = {}
    for ev in events:
        if ev.get("cat") != "Node" or not ev["name"].endswith("_kernel_time"):
            continue
        op = ev["args"].get("op_name", "?")
        by_op[op] += ev["dur"]
        node = ev["name"][: -len("_kernel_time")]
        entry = by_node.setdefault(node, [op, 0.0, ev["args"].get("output_type_shape")])
        entry[1] += ev["dur"]
    total = sum(by_op.values())
    n = runs + 1
    return {"median_ms": statistics.median(times), "kernel_ms": total / n / 1000,
            "ops": sorted(((op, us / n / 1000, us / total) for op, us in by_op.items()), key=lambda r: -r[1]),
            "nodes": sorted(((node, op, us / n / 1000, us / total, shape) for node, (op, us, shape)
                             in by_node.items()), key=lambda r: -r[2])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python tools/profile_graph.py")
    p.add_argument("--bundle", default="bundles/default")
    p.add_argument("--graph", default="adapt_step", help="graph role: encode, proxy_target, adapt_step, predict, ...")
    p.add_argument("--variant", default="fast")
    p.add_argument("--file", default=None, help="profile this ONNX file instead (same inputs as --graph)")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--data", default=None, help="a frame source URI (default: the first frame of TUM fr1/desk if "
                                                "present, else a random frame)")
    p.add_argument("--opt-level", default="all", choices=tuple(OPT_LEVELS))
    p.add_argument("--top", type=int, default=15)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    bundle = load_bundle(args.bundle)
    rgb, sparse = frame_for(args.data, bundle.height, bundle.width)
    feeds = graph_feeds(bundle, args.variant, args.graph, rgb, sparse)
    path = Path(args.file) if args.file else bundle.path / bundle.manifest["variants"][args.variant]["graphs"][args.graph]
    res = profile(path, feeds, args.runs, args.threads, args.opt_level)
    print(f"{path}: median {res['median_ms']:.1f} ms per run, kernels {res['kernel_ms']:.1f} ms "
          f"({args.threads} threads, opt level {args.opt_level}, {args.runs} runs)")
    print("op type                    ms/run   share")
    for op, ms, share in res["ops"][:args.top]:
        print(f"  {op:<24} {ms:>6.2f}  {100 * share:5.1f} %")
    print("nodes:")
    for node, op, ms, share, shape in res["nodes"][:args.top]:
        dims = "x".join(str(d) for d in shape[0].get("float", [])) if shape and isinstance(shape[0], dict) else ""
        print(f"  {node[:48]:<48} {op:<16} {ms:>6.2f} {100 * share:5.1f} %  {dims}")
    if args.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
