"""`proxytta` entry point. Each subcommand lives beside the code it drives and is imported only when it runs,
so `proxytta run` on a device never loads the torch exporter."""
from __future__ import annotations

import argparse
import importlib
import sys

# (name, module, one-line help). The module defines `add_arguments(parser)` and `run(args) -> int`.
COMMANDS: list[tuple[str, str, str]] = [
    ("data", "proxytta_edge.adapters.cmd_data", "inspect a source: `data info URI`, `data preview URI --out FILE.png`"),
    ("train", "proxytta_edge.export.cmd_train", "train a model on the source domain: stages 0 (pretrain), a (adaptation layer), b (proxy heads)"),
    ("sensitivity", "proxytta_edge.export.cmd_sensitivity", "the (I,z) / (I0,z) / (I,z0) sensitivity study of a model on a source"),
    ("proxy-check", "proxytta_edge.export.cmd_proxy_check", "are a model's proxy heads fit for adaptation: learned vs trivial proxy, ℓproxy under image shifts, gradient ratio"),
    ("export", "proxytta_edge.export.cmd_export", "write a bundle (ONNX graphs with gradient graphs) for one input size"),
    ("verify", "proxytta_edge.edge_runtime.cmd_verify", "check a bundle: onnx.checker, parity with torch, finite differences"),
    ("info", "proxytta_edge.edge_runtime.cmd_info", "show a bundle: graphs, sizes, inputs/outputs by role, presets, figures"),
    ("replay", "proxytta_edge.cmd_replay", "evaluate adaptation methods on a recorded stream (the main command)"),
    ("run", "proxytta_edge.cmd_run", "adapt live on a camera / range sensor, with status lines and saved state"),
    ("record", "proxytta_edge.cmd_record", "record any source: the kit's folder format, or a ROS 2 bag (MCAP)"),
    ("bench", "proxytta_edge.cmd_bench", "time the edge runtime against the pure-torch reference, side by side"),
    ("sweep", "proxytta_edge.cmd_sweep", "a replay grid (streams × methods × trials × settings) on Ray, resumable, with a report"),
    ("tune", "proxytta_edge.cmd_tune", "choose each method's preset from a sweep: a preset file or a new bundle"),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="proxytta",
        description="ProxyTTA on the edge: export a depth-completion network with gradient graphs, "
                    "adapt it online in onnxruntime, evaluate on recordings.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module, help_text in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        importlib.import_module(module).add_arguments(p)
    return parser


# commands that run the edge runtime's sessions: from the console they share one onnxruntime thread pool, sized
# once all of a command's options are known (`run` merges its config file first, so it builds the pool itself)
POOLED_COMMANDS = ("run", "replay", "bench", "sweep")


def main(argv: list[str] | None = None, shared_pool: bool = False) -> int:
    """`shared_pool`: put a device-side command's onnxruntime sessions on one process-wide pool
    (edge_runtime.bundle.use_shared_thread_pool); the console entry does, an in-process caller (a test) need not,
    since the pool is the process's for good."""
    from proxytta_edge.adapters.errors import KitError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_module", None):
        parser.print_help()
        return 2
    args.shared_pool = shared_pool and args.command in POOLED_COMMANDS
    if args.shared_pool and args.command != "run":  # their options are all on the command line
        from proxytta_edge.edge_runtime.bundle import use_shared_thread_pool

        use_shared_thread_pool(getattr(args, "threads", None), report=lambda s: print(s, file=sys.stderr))
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except KitError as exc:
        print(f"proxytta {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"proxytta {args.command}: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The `proxytta` console command."""
    sys.exit(main(shared_pool=True))


if __name__ == "__main__":
    entry()
