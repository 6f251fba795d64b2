"""`proxytta replay`: evaluate adaptation methods on a recorded stream, on the edge engine or the torch reference."""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from .defaults import DEFAULT_BUNDLE, DEFAULT_MODEL, SAMPLE_STREAM, add_engine_arguments, add_method_arguments

DEFAULT_METHODS = "none,lz-lsm,proxytta-fast"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", default=str(DEFAULT_BUNDLE), help="bundle folder (default: the shipped %(default)s)")
    p.add_argument("--data", default=SAMPLE_STREAM, help="source URI with ground truth (default: the built-in "
                   "shifted synthetic stream %(default)s)")
    p.add_argument("--methods", default=DEFAULT_METHODS, help="comma-separated: none, lz, lz-lsm, proxytta-fast "
                   "(fast bundle), proxytta, bn-adapt-loss (full bundle), bn-adapt, cotta (torch backend only); "
                   "default %(default)s")
    p.add_argument("--backend", choices=("onnx", "torch"), default="onnx",
                   help="onnx: the edge engine (onnxruntime + torch layer); torch: the pure-torch reference")
    p.add_argument("--model", default=None, help=f"model folder for --backend torch (default {DEFAULT_MODEL})")
    p.add_argument("--trials", type=int, default=3, help="trials (seeds of the sparse sampler), default %(default)s")
    p.add_argument("--frames", type=int, default=None, help="use at most N frames of the stream")
    p.add_argument("--report", default=None, help="write report.md, results.json, frames.csv and plots here")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object on the last line")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--presets", default=None, help="preset file (proxytta tune --presets FILE): its methods' "
                   "settings replace the bundle's presets")
    add_engine_arguments(p)
    add_method_arguments(p)


def run(args: argparse.Namespace) -> int:
    from adapters.errors import KitError
    from edge_runtime.bundle import load_bundle
    from edge_runtime.replay import format_table, replay
    from edge_runtime.report import write_report

    from .defaults import engine_factory, resolve_methods, set_threads, torch_factory

    if args.trials < 1:
        raise KitError(f"--trials must be at least 1, got {args.trials}")
    set_threads(args.threads)
    bundle = load_bundle(args.bundle)
    from edge_runtime.presets import load_presets

    methods = resolve_methods(bundle, args.methods, args, presets=load_presets(args.presets) if args.presets else None)
    m = bundle.manifest
    if args.backend == "onnx":
        factory = engine_factory(bundle, args)
    else:
        factory = torch_factory(args.model or m.get("source_model") or DEFAULT_MODEL, args)
    result = replay(args.data, methods, factory, trials=args.trials, height=m["input"]["height"],
                    width=m["input"]["width"], profile=m["profile"], progress=not args.quiet, max_frames=args.frames)
    print(format_table(result))
    if args.report:
        command = "proxytta " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        out = write_report(result, args.report, {"command": command, "bundle": str(args.bundle),
                                                 "backend": args.backend, "mode": args.mode, "threads": args.threads,
                                                 "eval_max": m["profile"]["eval_max"]})
        print(f"report: {Path(out) / 'report.md'}")
    if args.json:
        print(json.dumps(result.summary()))
    return 0
