"""Two bundles' engines on the same frames, alternating frame by frame in one process (and which goes first):
per-frame and per-stage medians and the ratio B / A, and how far their depths differ. For judging a change to
the exported graphs (a rewrite, hoisting) by what a frame costs, not one graph's time.

    python tools/ab_engines.py bundles/default runs/bundles/new --method proxytta-fast --frames 30
        [--data URI] [--threads 2] [--precision fp32|fp16|int8]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from proxytta_edge.adapters.source import open_source
from proxytta_edge.edge_runtime.bundle import load_bundle, use_shared_thread_pool
from proxytta_edge.edge_runtime.engine import STAGES, Engine
from proxytta_edge.edge_runtime.methods import get_method, methods_from_manifest

DEFAULT_DATA = "tum:../shared/data/real/tum_fr1_rpy_late"
WARMUP = 2
SETTLE_S = 0.1  # as proxytta bench: neither engine starts while the other's pool still spins


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python tools/ab_engines.py", description=__doc__.splitlines()[0])
    p.add_argument("bundles", nargs=2, help="bundle A (the baseline) and bundle B")
    p.add_argument("--method", default="proxytta-fast")
    p.add_argument("--frames", type=int, default=30, help="timed frames (after 2 warm-up frames)")
    p.add_argument("--data", default=DEFAULT_DATA)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--precision", default="fp32", choices=("fp32", "fp16", "int8"))
    args = p.parse_args(argv)
    use_shared_thread_pool(args.threads)  # as the device-side commands run
    engines = []
    for path in args.bundles:
        b = load_bundle(path)
        engines.append(Engine(b, get_method(args.method, table=methods_from_manifest(b.presets)), threads=args.threads,
                              predict_precision=args.precision))
    h, w = engines[0].height, engines[0].width
    with open_source(args.data, size=f"{h}x{w}") as src:
        frames = [src[i % len(src)] for i in range(WARMUP + args.frames)]
    totals: list[list[float]] = [[], []]
    stages: list[dict[str, list[float]]] = [{s: [] for s in STAGES}, {s: [] for s in STAGES}]
    worst = 0.0
    for i, f in enumerate(frames):
        depths = [None, None]
        for k in ((0, 1) if i % 2 else (1, 0)):
            time.sleep(SETTLE_S)
            r = engines[k].process(f.rgb, f.sparse, i)
            depths[k] = r.depth
            if i >= WARMUP:
                totals[k].append(r.timings_ms["total"])
                for s in STAGES:
                    stages[k][s].append(r.timings_ms.get(s, 0.0))
        worst = max(worst, float(np.abs(depths[1] - depths[0]).max() / np.abs(depths[0]).max()))
    a, b = np.median(totals[0]), np.median(totals[1])
    print(f"{args.method} ({args.precision}), {args.frames} frames of {args.data}: A {a:.1f} ms, B {b:.1f} ms per "
          f"frame, B/A = {b / a:.3f}")
    for s in STAGES:
        print(f"  {s:<20} {np.median(stages[0][s]):8.2f} {np.median(stages[1][s]):8.2f}")
    print(f"  max relative depth difference B vs A over the frames: {worst:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
