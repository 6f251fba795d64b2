"""`proxytta tune`: each method's preset chosen from a sweep on validation streams (lowest mean MAE over them, or
another metric), written as a preset file for `replay`/`run --presets FILE` or as a new bundle folder."""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sweep", required=True, help="a sweep folder (proxytta sweep --out DIR)")
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument("--out", default=None, help="write a new bundle folder: the sweep's bundle with these presets")
    target.add_argument("--presets", default=None, help="write a preset file (JSON) for replay/run --presets")
    p.add_argument("--bundle", default=None, help="the bundle to copy for --out (default: the sweep's bundle)")
    p.add_argument("--streams", default=None, help="validation streams, comma-separated (as given to the sweep, "
                   "or with their corruption); default: every stream of the sweep")
    p.add_argument("--methods", default=None, help="methods to tune, comma-separated (default: every method swept)")
    p.add_argument("--metric", default="mae_mm", choices=("mae_mm", "rmse_mm", "imae_1km", "irmse_1km"),
                   help="mean over the streams of this metric chooses (default %(default)s)")
    p.add_argument("--min-trials", type=int, default=None, help="trials per cell the choice needs (default 3: "
                   "fewer cannot tell settings from trial noise)")
    p.add_argument("--mode", default="adapt-then-predict", choices=("adapt-then-predict", "low-latency"),
                   help="only settings swept in this mode count (a preset holds no mode)")


def run(args: argparse.Namespace) -> int:
    from proxytta_edge.sweeps.aggregate import setting_label
    from proxytta_edge.sweeps.store import Store
    from proxytta_edge.sweeps.tune import MIN_TRIALS, choose, write_bundle, write_preset_file

    streams = [s.strip() for s in args.streams.split(",") if s.strip()] if args.streams else None
    methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods else None
    presets, record = choose(args.sweep, streams, args.metric, methods, args.mode,
                             MIN_TRIALS if args.min_trials is None else args.min_trials)

    def margin(m: dict | None, what: str) -> str:
        return f"{m['value']:+.2f} ± {m['spread']:.2f} over {what}" if m else f"no {what}"

    for name, r in record.items():
        kept = (f" (the paper's default, kept: the best, {setting_label(r['winner'])} at {r['winner_value']:.2f}, is "
                "within the trial spread of it)") if r["kept_default"] else ""
        print(f"{name}: {setting_label(r['setting'])} → {args.metric} {r['value']:.2f} ± {r['spread']:.2f}{kept} "
              f"(mean over {len(r['streams'])} stream(s), {r['trials']} trial(s)); winner "
              f"{margin(r['over_runner_up'], 'the runner-up')}, chosen {margin(r['over_none'], 'none')}")
    if args.presets:
        print(f"presets: {write_preset_file(args.presets, presets, record)}")
    else:
        doc = Store(args.sweep).read_grid()
        print(f"bundle: {write_bundle(args.bundle or doc['bundle'], args.out, presets, record, doc['bundle_hash'])}")
    return 0
