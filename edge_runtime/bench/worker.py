"""The runtime-only worker of `proxytta bench`: peak resident memory and start-up time of the device side alone.

Run as `python -m proxytta_edge.edge_runtime.bench.worker --bundle B [--frames N] [--threads T] [--method M]
[--frames-file F]`: it imports only the device side (never `export`, nor the torch reference, nor a data source),
processes N frames (from F, written by `save_frames`, else one random frame) and prints one JSON line with its peak
resident memory, import and start-up (bundle load → first prediction) times. `proxytta bench` runs it in a
subprocess (runner.py)."""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

PROG = "python -m proxytta_edge.edge_runtime.bench.worker"


def peak_rss_mb() -> float:
    """This process's peak resident memory. Linux: VmHWM of /proc/self/status, which starts afresh at exec;
    getrusage's ru_maxrss does not (a child started by a big parent reports the parent's peak)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux KiB (macOS bytes: rough)


def save_frames(path: str | Path, frames: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """Frames (rgb uint8 H×W×3, sparse float32 H×W) for the worker, so it needs no data source of its own."""
    from safetensors.numpy import save_file

    tensors = {}
    for i, (rgb, sparse) in enumerate(frames):
        tensors[f"rgb.{i}"] = np.ascontiguousarray(rgb, np.uint8)
        tensors[f"sparse.{i}"] = np.ascontiguousarray(sparse, np.float32)
    save_file(tensors, str(path))


def load_frames(path: str | Path) -> list[tuple[np.ndarray, np.ndarray]]:
    from safetensors.numpy import load_file

    t = load_file(str(path))
    return [(t[f"rgb.{i}"], t[f"sparse.{i}"]) for i in range(sum(k.startswith("rgb.") for k in t))]


def random_frame(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """A fixed random frame (seed 0): uint8 colour noise and 0.5 % sparse points at 0.5–4 m."""
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    sparse = np.where(rng.random((h, w)) < 0.005, rng.uniform(0.5, 4.0, (h, w)), 0).astype(np.float32)
    return rgb, sparse


def _worker(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog=PROG)
    p.add_argument("--bundle", required=True)
    p.add_argument("--method", default="proxytta-fast")
    p.add_argument("--mode", default="adapt-then-predict")
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--precision", default="fp32")
    p.add_argument("--frames-file", default=None, help="frames written by save_frames (default: one random frame)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from ..bundle import load_bundle, use_shared_thread_pool
    from ..engine import Engine
    from ..methods import get_method, methods_from_manifest

    import_ms = (time.perf_counter() - t0) * 1000
    pooled = use_shared_thread_pool(args.threads)  # as the device-side commands run
    given = load_frames(args.frames_file) if args.frames_file else []
    t1 = time.perf_counter()
    bundle = load_bundle(args.bundle)
    engine = Engine(bundle, get_method(args.method, table=methods_from_manifest(bundle.presets)), mode=args.mode,
                    threads=args.threads, predict_precision=args.precision)
    frames = given or [random_frame(bundle.height, bundle.width)]
    engine.process(*frames[0])
    startup_ms = (time.perf_counter() - t1) * 1000
    totals = [engine.process(*frames[i % len(frames)]).timings_ms["total"] for i in range(1, max(1, args.frames))]
    mods = sys.modules
    print(json.dumps({
        "method": args.method, "ort_thread_pool": "shared" if pooled else "per session",
        "peak_rss_mb": peak_rss_mb(), "import_ms": import_ms, "startup_ms": startup_ms,
        "frame_ms": float(np.median(totals)) if totals else None,
        "export_imported": any(m == "proxytta_edge.export" or m.startswith("proxytta_edge.export.") for m in mods),
        "torch_onnx_imported": "torch.onnx" in mods or "onnxscript" in mods,
        "sympy_imported": "sympy" in mods}))
    return 0


if __name__ == "__main__":
    from proxytta_edge.adapters.errors import KitError

    try:
        sys.exit(_worker(sys.argv[1:]))
    except KitError as exc:  # a bad argument is one line, as from the proxytta command
        sys.exit(f"{PROG}: error: {exc}")
