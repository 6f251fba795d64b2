"""What `run --rerun`'s un-adapted prediction (`none`) costs in memory: an adapting engine processes frames with
the viewer's `none` made (a) by viewer.LiveViewer from the engine's own sessions, (b) by a second `none` engine
on the same Bundle (its session cache hands it the same sessions), (c) by a second engine on a second load of the
bundle (its own sessions), or (d) not at all. Each in a fresh process; prints resident memory before and after.

    python tools/viewer_memory.py [--bundle bundles/default] [--frames 5] [--threads 1]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from proxytta_edge.edge_runtime.bundle import load_bundle  # noqa: E402
from proxytta_edge.edge_runtime.engine import Engine  # noqa: E402
from proxytta_edge.edge_runtime.run_options import resolve_method  # noqa: E402
from proxytta_edge.edge_runtime.viewer import LiveViewer  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
WAYS = ("live-viewer", "second-engine", "second-bundle", "off")


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def measure(bundle_dir: str, way: str, frames: int, threads: int) -> str:
    bundle = load_bundle(bundle_dir)
    engine = Engine(bundle, resolve_method(bundle, "proxytta-fast", {}), threads=threads)
    g = np.random.default_rng(0)
    h, w = engine.height, engine.width
    frame = SimpleNamespace(rgb=g.integers(0, 255, (h, w, 3), dtype=np.uint8),
                            sparse=np.where(g.random((h, w)) < 0.01, 2.0, 0.0).astype(np.float32))
    for i in range(3):
        engine.process(frame.rgb, frame.sparse, i)
    before = rss_mb()
    if way == "live-viewer":
        live = LiveViewer(None, None)
        none = lambda: live.source_prediction(engine, frame)  # noqa: E731
    elif way in ("second-engine", "second-bundle"):
        other = load_bundle(bundle_dir) if way == "second-bundle" else bundle
        second = Engine(other, resolve_method(other, "none", {}), threads=threads)
        none = lambda: second.process(frame.rgb, frame.sparse)  # noqa: E731
    else:
        none = lambda: None  # noqa: E731
    for i in range(frames):
        none()
        engine.process(frame.rgb, frame.sparse, i)
    after = rss_mb()
    return f"{way:<14} rss {before:.0f} MB before, {after:.0f} MB after {frames} frames: {after - before:+.0f} MB"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default=str(REPO / "bundles" / "default"))
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--way", choices=WAYS, help=argparse.SUPPRESS)  # one measurement, in this process
    a = ap.parse_args()
    if a.way:
        print(measure(a.bundle, a.way, a.frames, a.threads))
        return
    for way in WAYS:  # a fresh process each: what one allocated never lowers the next one's figure
        subprocess.run([sys.executable, __file__, "--bundle", a.bundle, "--frames", str(a.frames), "--threads",
                        str(a.threads), "--way", way], check=True)


if __name__ == "__main__":
    main()
