"""How fast the synthetic source renders and how long a sparse sampler takes on one frame (docs/SOURCES.md).

    OMP_NUM_THREADS=1 taskset -c 1 python tools/source_speed.py --size 240x320 --frames 150
    OMP_NUM_THREADS=1 taskset -c 1 python tools/source_speed.py --sampler harris --size 480x640 --runs 10

Rendering: frames per second of `adapters.synthetic.bench` (cold start excluded, frames spread over two rooms).
Sampler: the median time of `adapters.sparse.make_sampler(SPEC)` on one rendered frame, the points it kept and
their mean nearest-neighbour spacing (harris without its non-maximum suppression clumps: ~3 px)."""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from proxytta_edge.adapters.sparse import make_sampler
from proxytta_edge.adapters.synthetic import SHIFTS, bench, render_frame


def sampler_time(spec: str, height: int, width: int, runs: int) -> dict[str, float]:
    """{"median_ms", "points", "spacing_px"} of one sampler on a rendered frame, `runs` seeds."""
    from scipy.spatial import cKDTree

    rgb, depth, _ = render_frame(0, 10, height, width)
    sampler = make_sampler(spec)
    sampler(depth, rgb, np.random.default_rng(0))  # warm-up: imports
    times, out = [], depth
    for i in range(runs):
        t0 = time.perf_counter()
        out = sampler(depth, rgb, np.random.default_rng(i))
        times.append(time.perf_counter() - t0)
    v, u = np.nonzero(out)
    spacing = cKDTree(np.c_[v, u]).query(np.c_[v, u], k=2)[0][:, 1].mean() if len(v) > 1 else float("nan")
    return {"median_ms": float(np.median(times)) * 1e3, "points": int(len(v)), "spacing_px": float(spacing)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python tools/source_speed.py", description=__doc__.splitlines()[0])
    p.add_argument("--size", default="240x320", help="HxW (default %(default)s)")
    p.add_argument("--frames", type=int, default=60, help="frames rendered for the rate (default %(default)s)")
    p.add_argument("--shift", default="none", choices=SHIFTS)
    p.add_argument("--sampler", default=None, metavar="SPEC", help="time this sampler (harris, uniform:0.005, ...) "
                   "instead of the rendering")
    p.add_argument("--runs", type=int, default=10, help="sampler runs (default %(default)s)")
    args = p.parse_args(argv)
    try:
        h, w = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        p.error(f"--size {args.size}: expected HxW, e.g. 240x320")
    import cv2

    cv2.setNumThreads(1)  # one core, as the published figures say
    if args.sampler:
        r = sampler_time(args.sampler, h, w, args.runs)
        print(f"{args.sampler} at {h}x{w}: median {r['median_ms']:.0f} ms over {args.runs} runs, {r['points']} points, "
              f"mean nearest-neighbour spacing {r['spacing_px']:.1f} px")
    else:
        print(f"synthetic {h}x{w} shift={args.shift}: {bench(h, w, args.frames, args.shift):.1f} frames/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
