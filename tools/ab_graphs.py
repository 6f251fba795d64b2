"""Two ONNX files of the same graph role, timed alternately on one real frame's inputs (same process, same
session settings), with their outputs compared: the measure of a graph rewrite.

    python tools/ab_graphs.py --bundle bundles/default --graph adapt_step A.onnx B.onnx [--runs 30] [--threads 2]

Prints each file's median ms, B/A, and the largest relative output difference (L2 per output)."""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np


from common import OPT_LEVELS, frame_for

from proxytta_edge.edge_runtime.bench.flops import graph_feeds
from proxytta_edge.edge_runtime.bundle import load_bundle


def session(path: str, threads: int, opt_level: str = "all"):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = getattr(ort.GraphOptimizationLevel, OPT_LEVELS[opt_level])
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.log_severity_level = 3
    return ort.InferenceSession(path, sess_options=opts, providers=["CPUExecutionProvider"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python tools/ab_graphs.py", description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="+", help="ONNX files (the first is the baseline)")
    p.add_argument("--bundle", default="bundles/default")
    p.add_argument("--graph", default="adapt_step")
    p.add_argument("--variant", default="fast")
    p.add_argument("--runs", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--opt-levels", default=None, help="optimisation level per file, comma-separated "
                   f"({', '.join(OPT_LEVELS)}; default all)")
    args = p.parse_args(argv)
    bundle = load_bundle(args.bundle)
    feeds = graph_feeds(bundle, args.variant, args.graph, *frame_for(None, bundle.height, bundle.width))
    levels = args.opt_levels.split(",") if args.opt_levels else ["all"] * len(args.files)
    if any(lv not in OPT_LEVELS for lv in levels):
        p.error(f"--opt-levels {args.opt_levels}: each must be one of {', '.join(OPT_LEVELS)}")
    sessions = [session(f, args.threads, lv) for f, lv in zip(args.files, levels)]
    outs = [s.run(None, feeds) for s in sessions]
    times: list[list[float]] = [[] for _ in sessions]
    for k in range(args.runs):
        order = list(range(len(sessions)))
        order = order if k % 2 == 0 else order[::-1]
        for i in order:
            t = time.perf_counter()
            sessions[i].run(None, feeds)
            times[i].append((time.perf_counter() - t) * 1000)
    base = statistics.median(times[0])
    names = [o.name for o in sessions[0].get_outputs()]
    for f, lv, ts, out in zip(args.files, levels, times, outs):
        diffs = [float(np.linalg.norm(b - a) / max(np.linalg.norm(a), 1e-30)) for a, b in zip(outs[0], out)]
        worst = max(zip(diffs, names))
        print(f"{f} [{lv}]: median {statistics.median(ts):.1f} ms, ×{statistics.median(ts) / base:.3f} of the first; "
              f"largest output difference {worst[0]:.1e} ({worst[1]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
