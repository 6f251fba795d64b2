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
                   "(fast bundle), proxytta, bn-adapt-loss (full bundle), bn-adapt, cotta (torch backend only), and "
                   "the no-network fills of the sparse input nearest, linear; default %(default)s")
    p.add_argument("--backend", choices=("onnx", "torch"), default="onnx",
                   help="onnx: the edge engine (onnxruntime + torch layer); torch: the pure-torch reference")
    p.add_argument("--model", default=None, help=f"model folder for --backend torch, and the source model of the "
                   f"report's proxy-embedding figure (default: the bundle's source model, else {DEFAULT_MODEL})")
    p.add_argument("--arch", default=None, help="--backend torch: the network the model folder must hold (edgedc, "
                   "msgchn or package.module:Class; default: what its config.json says)")
    p.add_argument("--trials", type=int, default=3, help="trials (seeds of the sparse sampler), default %(default)s")
    p.add_argument("--frames", type=int, default=None, help="use at most N frames of the stream")
    p.add_argument("--corruptions", default=None, metavar="NAME:SEV,...",
                   help="also run the stream under these image corruptions (e.g. dark:3,fog:3,motion_blur:3,"
                        "gaussian_noise:3,jpeg:3; families in adapters/corruptions.py) and report each method's mCE "
                        "and mRR (RoboDepth-style, normalised by 'none', which must be among --methods)")
    p.add_argument("--corrupt-sparse", action="store_true", help="with --corruptions: re-sample the sparse input on "
                   "the corrupted image (a VIO-corner sensor in the same light) instead of keeping the clean frame's")
    p.add_argument("--report", default=None, help="write report.md, results.json, frames.csv and plots here")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object on the last line")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--presets", default=None, help="preset file (proxytta tune --presets FILE): its methods' "
                   "settings replace the bundle's presets")
    p.add_argument("--no-monitor", action="store_true", help="switch the accuracy monitor off (no probe frames, no "
                   "monitor resets): what a method does without it, e.g. to measure what the monitor saves")
    p.add_argument("--rerun", nargs="?", const="spawn", default=None, metavar="FILE.rrd|ADDRESS",
                   help="log each frame of the first trial (images, sparse input, every method's prediction and error, "
                        "losses, monitor decisions) to Rerun: bare flag spawns a viewer, FILE.rrd saves a recording, "
                        "HOST:PORT streams to a running viewer (docs/ROS.md)")
    add_engine_arguments(p)
    add_method_arguments(p)


def run(args: argparse.Namespace) -> int:
    from proxytta_edge.adapters.corruptions import parse_list
    from proxytta_edge.adapters.errors import KitError
    from proxytta_edge.edge_runtime.baselines import BASELINE_METHODS, BaselineBackend
    from proxytta_edge.edge_runtime.bundle import load_bundle, require_verified
    from proxytta_edge.edge_runtime.presets import load_presets
    from proxytta_edge.edge_runtime.replay import evaluate, format_robustness, format_table
    from proxytta_edge.edge_runtime.run_options import bundle_methods
    from proxytta_edge.edge_runtime.report import write_report
    from proxytta_edge.edge_runtime.viewer import open_viewer

    from .defaults import engine_factory, resolve_methods, set_threads, source_model, torch_factory

    if args.trials < 1:
        raise KitError(f"--trials must be at least 1, got {args.trials}")
    if args.frames is not None and args.frames < 1:
        raise KitError(f"--frames must be at least 1, got {args.frames}")
    names = [n.strip() for n in args.methods.split(",") if n.strip()]
    corruptions = []
    if args.corrupt_sparse and not args.corruptions:
        raise KitError("--corrupt-sparse re-samples the sparse input of the --corruptions runs; give --corruptions")
    if args.corruptions:
        try:
            corruptions = [str(c) for c in parse_list(args.corruptions)]
        except ValueError as exc:
            raise KitError(f"--corruptions {args.corruptions}: {exc}") from None
        if "none" not in names:
            raise KitError("--corruptions: mCE is normalised by the un-adapted network, so --methods must include 'none'")
        if "corrupt=" in args.data or "corrupt_sparse=" in args.data:
            raise KitError(f"--corruptions with a --data URI that already has corrupt= (use --corrupt-sparse for "
                           f"corrupt_sparse): {args.data}")
    set_threads(args.threads)
    bundle = require_verified(load_bundle(args.bundle), allow=True, report=lambda s: print(s, file=sys.stderr))
    known = [*bundle_methods(bundle, args.presets), *BASELINE_METHODS]  # every name --methods takes
    for name in names:
        if name not in known:
            raise KitError(f"--methods: unknown method '{name}' (known: {', '.join(known)})")
    networks = ",".join(n for n in names if n not in BASELINE_METHODS)
    resolved = iter(resolve_methods(bundle, networks, args, presets=load_presets(args.presets) if args.presets
                                    else None) if networks else [])
    methods = [BASELINE_METHODS[n] if n in BASELINE_METHODS else next(resolved) for n in names]  # the user's order
    m = bundle.manifest
    model_dir = source_model(bundle, args.model)
    network_factory = engine_factory(bundle, args) if args.backend == "onnx" else torch_factory(model_dir, args, bundle)

    def factory(method, trial: int):
        return BaselineBackend(method.name) if method.name in BASELINE_METHODS else network_factory(method, trial)

    viewer = open_viewer(args.rerun, m["profile"])

    def log_first_trial(trial: int, k: int, frame, results) -> None:  # the viewer sees the clean stream's first trial
        if trial == 0:
            viewer.log(k, frame, results)

    try:
        ev = evaluate(args.data, methods, factory, corruptions=corruptions, corrupt_sparse=args.corrupt_sparse,
                      on_clean_frame=log_first_trial if viewer is not None else None,
                      on_run=lambda r: print(format_table(r)), trials=args.trials, height=m["input"]["height"],
                      width=m["input"]["width"], profile=m["profile"], progress=not args.quiet,
                      max_frames=args.frames)
    finally:
        if viewer is not None:
            viewer.close()
    result, shifted, rob = ev.clean, ev.corrupted, ev.robustness
    _flag_untuned(bundle, names, args)
    if rob:
        print(format_robustness(rob))
    if args.report:
        command = "proxytta " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        out = write_report(result, args.report, {"command": command, "bundle": str(args.bundle),
                                                 "backend": args.backend, "mode": args.mode, "threads": args.threads,
                                                 "eval_max": m["profile"]["eval_max"]},
                           corrupted=shifted, robustness=rob, embeddings=_embeddings(result, bundle, model_dir))
        print(f"report: {Path(out) / 'report.md'}")
    if args.json:
        summary = result.summary()
        if rob:  # the clean run keeps the documented shape; the shifted runs and the robustness are added beside it
            summary["corruptions"] = {c: r.summary() for c, r in shifted.items()}
            summary["robustness"] = rob
        print(json.dumps(summary))
    return 0


def _flag_untuned(bundle, names: list[str], args: argparse.Namespace) -> None:
    """Under the table: the replayed methods whose settings are the bundle's presets that no sweep chose (not
    replaced by --presets FILE, nor by a method flag such as --lr)."""
    from proxytta_edge.edge_runtime.bundle import untuned_note
    from proxytta_edge.edge_runtime.presets import load_presets

    from .defaults import METHOD_OVERRIDES

    if any(getattr(args, k, None) is not None for k in METHOD_OVERRIDES):
        return
    replaced = set(load_presets(args.presets)) if args.presets else set()
    note = untuned_note(bundle, [n for n in names if n not in replaced])
    if note:
        print(f"! {note}")


def _embeddings(result, bundle, model_dir) -> dict | None:
    """Proxy embeddings of the report's panel frame, or None (the torch model is needed; see export/embeddings)."""
    from proxytta_edge.export.embeddings import panel_embeddings

    return panel_embeddings(result.panel, bundle, model_dir)
