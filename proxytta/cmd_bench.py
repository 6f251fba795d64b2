"""`proxytta bench`: parses the options and runs edge_runtime/bench/runner.py (what is timed and how is described
there, and the parts of the bench in edge_runtime/bench/__init__.py) with the torch reference of
export/timed_reference.py, then prints the table (edge_runtime/bench/table.py) and, with --json, the same figures
as one JSON object on the last line."""
from __future__ import annotations

import argparse
import json

from .defaults import DEFAULT_BUNDLE, DEFAULT_MODEL, SAMPLE_STREAM, source_model

BENCH_METHODS = ("none", "proxytta-fast", "proxytta")
MODES = ("adapt-then-predict", "low-latency")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", default=str(DEFAULT_BUNDLE), help="bundle folder (default %(default)s)")
    p.add_argument("--model", default=None, help="torch model for the reference (default: the model folder the "
                   f"bundle was exported from, found by its weights' hash, else {DEFAULT_MODEL})")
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
    p.add_argument("--compiled", action=argparse.BooleanOptionalAction, default=False,
                   help="also time the torch reference under torch.compile (off by default: its compilation takes "
                        "minutes on a small CPU)")
    p.add_argument("--compile-backend", default="inductor", help="torch.compile backend of the compiled reference "
                   "(default %(default)s; 'eager' checks the code path without compiling)")
    p.add_argument("--size", default=None, metavar="HxW[,HxW...]",
                   help="also time the runtime at these input sizes (bundles exported for them into a temp folder)")
    p.add_argument("--parity-lr", type=float, default=1e-2, help="learning rate of the parity row, which compares "
                   "the engine's adapted weights with the reference's (default %(default)s: one that moves them)")
    p.add_argument("--settle-s", type=float, default=0.1, help="idle seconds between two sides' frames, longer than "
                   "either side's thread pool spins after its work (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object on the last line")


def run(args: argparse.Namespace) -> int:
    from proxytta_edge.edge_runtime.bench.table import format_bench
    from proxytta_edge.edge_runtime.bench.runner import BenchOptions, parse_sizes, run_bench
    from proxytta_edge.edge_runtime.bundle import load_bundle
    from proxytta_edge.export.timed_reference import TorchReferences

    split = lambda text: tuple(t for t in text.split(",") if t)  # noqa: E731
    opts = BenchOptions(data=args.data, methods=split(args.methods), modes=split(args.modes), frames=args.frames,
                        warmup=args.warmup, threads=args.threads, precision=args.precision,
                        worker_frames=args.worker_frames, sizes=parse_sizes(args.size) if args.size else (),
                        settle_s=args.settle_s, parity_lr=args.parity_lr)
    bundle = load_bundle(args.bundle)
    refs = TorchReferences(source_model(bundle, args.model), args.arch, bundle, compiled=args.compiled,
                           compile_backend=args.compile_backend)
    result = run_bench(opts, bundle, refs)
    print(format_bench(result))
    if args.json:
        print(json.dumps(result))
    return 0


