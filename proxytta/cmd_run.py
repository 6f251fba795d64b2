"""`proxytta run`: parse the options (command line over config file over built-in defaults) and start the device
service (edge_runtime.service), which owns the loop, the state, the stop and the outputs."""
from __future__ import annotations

import argparse
import os
import sys

from .defaults import DEFAULT_BUNDLE


def add_arguments(p: argparse.ArgumentParser) -> None:
    from proxytta_edge.edge_runtime.run_options import add_arguments as add_options

    add_options(p, section="run")  # no defaults here: config values fill in what the command line leaves out
    add_options(p, section="method", group="method overrides (default: the bundle's presets)")
    p.add_argument("--rerun", nargs="?", const="spawn", default=None, metavar="FILE.rrd|ADDRESS",
                   help="log each frame (image, sparse input, prediction before and after adaptation, losses, monitor "
                        "decisions) to Rerun: bare flag spawns a viewer, FILE.rrd saves a recording, HOST:PORT streams "
                        "to a running viewer, e.g. on a laptop (docs/ROS.md)")


def run(args: argparse.Namespace) -> int:
    from proxytta_edge.edge_runtime.run_options import merge
    from proxytta_edge.edge_runtime.service import Service
    from proxytta_edge.edge_runtime.viewer import LiveViewer, open_viewer

    from .config import load_config

    # a bad config or option fails here, before any device is opened
    opts = merge(args, load_config(args.config) if args.config else None)
    if getattr(args, "shared_pool", False):  # sized by the merged options: a config-only `threads` counts
        from proxytta_edge.edge_runtime.bundle import use_shared_thread_pool

        use_shared_thread_pool(opts.threads, report=lambda s: print(s, file=sys.stderr))
    service = Service(opts, default_bundle=DEFAULT_BUNDLE)
    viewer = open_viewer(args.rerun)
    if viewer is not None:  # one call per frame, on the loop's thread; its failures never end the run
        service.viewer = LiveViewer(viewer, service)
    try:
        with service.handle_signals():  # restored however run ends, a source that fails to open included
            code = service.run()
    finally:
        if viewer is not None:
            viewer.close()
    if _started_as_run():
        # The state is saved, outputs closed, source released: skip the interpreter's teardown of torch,
        # onnxruntime and OpenCV thread pools, which on a loaded device takes seconds a stop cannot spare.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _started_as_run() -> bool:
    """Whether this process is `proxytta run` itself (not a host that called the CLI in-process, e.g. a test)."""
    return sys.argv[1:2] == ["run"] and os.path.basename(sys.argv[0]) in ("proxytta", "cli.py")
