"""What `--rerun` costs a frame: a replay of one trial with the viewer off (the loop's `on_frame` is None) and on
(every frame logged to a .rrd file), alternating runs in one process. Prints the median frame time (all methods'
engine time plus the logging) off and on, the median time of one frame's logging, and the recording's size.

    python tools/viewer_cost.py [--data URI] [--methods none,proxytta-fast] [--frames 30] [--repeats 2]
        [--threads 1] [--bundle bundles/default]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from proxytta_edge.edge_runtime.bundle import load_bundle  # noqa: E402
from proxytta_edge.edge_runtime.engine import Engine  # noqa: E402
from proxytta_edge.edge_runtime.replay import replay  # noqa: E402
from proxytta_edge.edge_runtime.run_options import resolve_method  # noqa: E402
from proxytta_edge.edge_runtime.viewer import Viewer  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default=str(REPO / "bundles" / "default"))
    ap.add_argument("--data", default=f"tum:{REPO.parent / 'shared/data/real/tum_fr1_rpy_late'}?frames=0:30")
    ap.add_argument("--methods", default="none,proxytta-fast")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    bundle = load_bundle(a.bundle)
    m = bundle.manifest
    methods = [resolve_method(bundle, n, {}) for n in a.methods.split(",")]
    per_frame: dict[str, list[float]] = {"off": [], "on": []}
    log_ms: list[float] = []
    size = 0
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.repeats):
            for mode in ("off", "on"):
                viewer = Viewer(str(Path(tmp) / f"{r}.rrd"), m["profile"]) if mode == "on" else None

                def on_frame(trial, k, frame, results, viewer=viewer):
                    t = time.perf_counter()
                    viewer.log(k, frame, results)
                    log_ms.append(1e3 * (time.perf_counter() - t))

                t0 = time.perf_counter()
                res = replay(a.data, methods, lambda spec, trial: Engine(bundle, spec, threads=a.threads), trials=1,
                             height=m["input"]["height"], width=m["input"]["width"], profile=m["profile"],
                             progress=False, max_frames=a.frames, on_frame=on_frame if viewer is not None else None)
                if viewer is not None:
                    viewer.close()
                    size = (Path(tmp) / f"{r}.rrd").stat().st_size
                per_frame[mode].append(1e3 * (time.perf_counter() - t0) / res.frames)
    print(f"{a.data}, {a.methods}, {m['input']['width']}×{m['input']['height']}, {res.frames} frames × "
          f"{a.repeats} repeats (off and on alternating), {a.threads} thread(s)")
    for mode in ("off", "on"):  # a whole replay's wall time per frame: read, sample, every method, logging
        print(f"frame time {mode:<4} {' '.join(f'{v:.1f}' for v in per_frame[mode])} ms (per repeat)")
    print(f"logging         median {np.median(log_ms):.1f} ms, p95 {np.percentile(log_ms, 95):.1f} ms per frame")
    print(f"recording       {size / res.frames / 1e6:.2f} MB per frame")


if __name__ == "__main__":
    main()
