"""`proxytta sweep`: a replay grid (streams × methods × trials × settings) as Ray tasks, with a resumable result
store, an aggregated report and plots. The options mirror `replay`; a swept option takes comma-separated values."""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from .defaults import DEFAULT_BUNDLE, SAMPLE_STREAM


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", action="append", default=None, help="stream URI(s) with ground truth, comma-separated "
                   f"or repeated (default: the built-in {SAMPLE_STREAM})")
    p.add_argument("--methods", default=None, help="comma-separated methods (default none,lz-lsm,proxytta-fast)")
    p.add_argument("--trials", type=int, default=None, help="trials per cell group (default 3, as replay)")
    p.add_argument("--grid", default=None, help="TOML grid file (top level: bundle, data, methods, trials, frames, "
                   "threads; [grid]: lr, inner_iter, w_z, w_sm, w_proxy, mode, corruptions lists); options override it")
    p.add_argument("--out", required=True, help="sweep folder: the result store (resumable), report.md, plots")
    p.add_argument("--address", default=None, help="an existing Ray cluster: ray://HOST:PORT (needs ray[client]) or "
                   "auto; default: a local Ray instance on all cores of this machine")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray instance (default: all cores)")
    p.add_argument("--threads", type=int, default=None, help="threads per cell (its Ray num_cpus), default 1")
    p.add_argument("--bundle", default=None, help=f"bundle folder (default {DEFAULT_BUNDLE})")
    p.add_argument("--presets", default=None, help="preset file whose settings replace the bundle's (the grid's base)")
    p.add_argument("--frames", type=int, default=None, help="use at most N frames of each stream")
    g = p.add_argument_group("swept values (comma-separated; default: the presets)")
    g.add_argument("--lr", default=None)
    g.add_argument("--inner-iter", default=None)
    g.add_argument("--w-z", default=None)
    g.add_argument("--w-sm", default=None, help="applied to methods with ℓsm in their preset")
    g.add_argument("--w-proxy", default=None, help="applied to methods with ℓproxy in their preset")
    g.add_argument("--mode", default=None, help="adapt-then-predict,low-latency")
    g.add_argument("--corruptions", default=None, help="NAME:SEVERITY list added to each stream URI as "
                   "corrupt=NAME:SEVERITY; 'none' keeps the plain stream (e.g. none,fog:3)")
    p.add_argument("--metric", default="mae_mm", choices=("mae_mm", "rmse_mm", "imae_1km", "irmse_1km"),
                   help="what chooses the best setting per method (default %(default)s)")
    p.add_argument("--heatmap", default=None, help="two swept parameters for the heat map, e.g. lr,w_proxy "
                   "(default: the first two swept)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object on the last line")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def build_grid(args: argparse.Namespace):
    from proxytta_edge.adapters.errors import KitError
    from proxytta_edge.sweeps.grid import METHOD_PARAMS, SWEPT, Grid, load_grid_file, parse_list

    doc = load_grid_file(args.grid) if args.grid else {}
    data = [u.strip() for d in args.data for u in d.split(",") if u.strip()] if args.data else \
        doc.get("data", [SAMPLE_STREAM])
    methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods else \
        doc.get("methods", ["none", "lz-lsm", "proxytta-fast"])
    values = {k: list(v) for k, v in doc.get("grid", {}).items()}
    for key in SWEPT:
        given = parse_list(getattr(args, key), METHOD_PARAMS.get(key, str), key)
        if given is not None:
            values[key] = given
    grid = Grid(bundle=args.bundle or doc.get("bundle") or str(DEFAULT_BUNDLE), data=data, methods=methods,
                trials=args.trials if args.trials is not None else doc.get("trials", 3),
                frames=args.frames if args.frames is not None else doc.get("frames"),
                threads=args.threads if args.threads is not None else doc.get("threads", 1), values=values)
    if grid.trials < 1:
        raise KitError(f"--trials must be at least 1, got {grid.trials}")
    if grid.threads < 1:
        raise KitError(f"--threads must be at least 1, got {grid.threads}")
    if grid.frames is not None and grid.frames < 1:
        raise KitError(f"--frames must be at least 1, got {grid.frames}")
    if not data or not methods:
        raise KitError("the grid needs at least one stream (--data) and one method (--methods)")
    return grid


def run(args: argparse.Namespace) -> int:
    from proxytta_edge.adapters.errors import KitError
    from proxytta_edge.sweeps.aggregate import results_document, setting_label
    from proxytta_edge.sweeps.report import write_report
    from proxytta_edge.sweeps.runner import run_sweep

    grid = build_grid(args)
    heatmap = None
    if args.heatmap:
        heatmap = tuple(k.strip() for k in args.heatmap.split(","))
        if len(heatmap) != 2:
            raise KitError(f"--heatmap takes two swept parameters, e.g. lr,w_proxy; got '{args.heatmap}'")
    presets = None
    if args.presets:
        from proxytta_edge.edge_runtime.presets import load_presets

        presets = load_presets(args.presets)
    out = Path(args.out)
    outcome = run_sweep(grid, out, address=args.address, num_cpus=args.num_cpus, presets=presets,
                        progress=not args.quiet)
    results, entries, best = results_document(grid, out, args.metric, outcome)
    command = "proxytta " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    write_report(out, entries, results, best, args.metric, grid.swept(), heatmap, command)
    for f in results["failed"]:
        print(f"failed: {f['method']} trial {f['trial']} on {f['data']}: {f['error']}", file=sys.stderr)
    print(f"{results['cells']['done']}/{results['cells']['total']} cells done ({outcome.computed} computed now, "
          f"{outcome.cached} from the store), {len(results['failed'])} failed; {outcome.wall_s:.1f} s")
    for method, b in results["best"].items():
        print(f"best {method}: {setting_label(b['setting'])} → {args.metric} {b['value']:.2f}, "
              f"{b['latency_ms']:.1f} ms")
    print(f"report: {out / 'report.md'}")
    if args.json:
        print(json.dumps(results))
    return 0
