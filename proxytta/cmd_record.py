"""`proxytta record`: write any source to the kit's `folder:` format; Ctrl-C / SIGTERM ends cleanly (a second
signal at once)."""
from __future__ import annotations

import argparse
import os
import shlex
import signal
import sys
from typing import Any


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--source", required=True, help="source URI (oak://, cam:0, cam:0+serial:..., or any recorded URI)")
    p.add_argument("--out", required=True, help="recording folder to create (replay it with folder:OUT)")
    p.add_argument("--format", choices=("folder", "rosbag"), default="folder",
                   help="folder: the kit's own format (default); rosbag: a ROS 2 bag folder, MCAP storage "
                        "(read back with rosbag:OUT?...)")
    p.add_argument("--frames", type=int, default=None, help="stop after N frames (default: until Ctrl-C / the end)")
    p.add_argument("--append", action="store_true", help="continue the recording already in --out (numbering goes "
                   "on after its last complete frame) instead of refusing a folder that holds one")


def run(args: argparse.Namespace) -> int:
    from proxytta_edge.adapters import open_source
    from proxytta_edge.adapters.errors import KitError

    if args.frames is not None and args.frames < 1:
        raise KitError(f"--frames must be ≥ 1, got {args.frames}")
    state: dict[str, Any] = {"stopped": False, "source": None}

    def _stop(signum: int, _frame: Any) -> None:
        if state["stopped"]:
            os.write(2, f"proxytta record: second {signal.Signals(signum).name}: exiting at once\n".encode())
            os._exit(128 + signum)
        state["stopped"] = True
        if state["source"] is not None:
            state["source"].stop()  # a source waiting for its sensor returns within a fraction of a second

    old: dict[int, Any] = {}
    n = 0
    try:
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, _stop)
        source = state["source"] = open_source(args.source)
        try:
            # folder: frames are encoded and written on the writer's thread; `block`: every frame is kept
            with _writer(args) as w:
                for frame in source:
                    if state["stopped"]:
                        break
                    w.write(frame)
                    n += 1
                    if args.frames and n >= args.frames:
                        break
                    if n % 30 == 0:
                        print(f"recorded {n} frames", file=sys.stderr, flush=True)
        finally:
            source.close()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    uri = getattr(w, "uri", f"folder:{args.out}")
    print(f"recorded {n} frames to {args.out}; replay: proxytta replay --data {shlex.quote(uri)}")
    return 0


def _writer(args: argparse.Namespace) -> Any:
    if args.format == "rosbag":
        from proxytta_edge.adapters.errors import KitError
        from proxytta_edge.adapters.rosbag_io import RosbagWriter

        if args.append:
            raise KitError("record: --append continues the kit's folder format only; a rosbag recording is "
                           "written whole (use --format folder, or a new --out)")
        return RosbagWriter(args.out, sensor_meta={"source": args.source})
    from proxytta_edge.adapters.recording import RecordingWriter

    return RecordingWriter(args.out, sensor_meta={"source": args.source}, background=True, block=True,
                           append=args.append)
