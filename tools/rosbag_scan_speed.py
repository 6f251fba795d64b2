"""How long opening a `rosbag:` source takes: the one pass over the chosen topics that indexes their header
stamps (docs/ROS.md).

    nice -n 10 python tools/rosbag_scan_speed.py --frames 1000 --size 240x320 --repeats 3

Writes (or reuses, `--bag`) a ROS 2 / MCAP bag of FRAMES colour frames (Image rgb8), registered depth (Image
32FC1) and CameraInfo at 30 Hz with rosbags' own writer, then times `open_source` on it REPEATS times; the bag's
modification time is touched before each open so the source scans it anew instead of reusing its index."""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from proxytta_edge.adapters import open_source

TOPICS = ("/cam/color/image_raw", "/cam/depth/image", "/cam/color/camera_info")


def write_bag(path: Path, frames: int, height: int, width: int) -> None:
    """A bag of `frames` rgb8 + 32FC1 + CameraInfo triples, written with rosbags' ROS 2 writer."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8).reshape(-1)
    depth = rng.uniform(0.5, 5, (height, width)).astype(np.float32).reshape(-1).view(np.uint8)
    fx = 0.8 * width
    k = np.array([fx, 0, width / 2, 0, fx, height / 2, 0, 0, 1], float)
    p = np.array([fx, 0, width / 2, 0, 0, fx, height / 2, 0, 0, 0, 1, 0], float)
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = [w.add_connection(t, m, typestore=ts) for t, m in zip(TOPICS, (
            "sensor_msgs/msg/Image", "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"))]
        for i in range(frames):
            ns = 1_700_000_000_000_000_000 + i * 33_333_333
            hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9,
                                                                                   nanosec=ns % 10**9),
                                           frame_id="camera_color_optical_frame")
            msgs = (T["sensor_msgs/msg/Image"](header=hdr, height=height, width=width, encoding="rgb8",
                                                is_bigendian=0, step=3 * width, data=rgb),
                    T["sensor_msgs/msg/Image"](header=hdr, height=height, width=width, encoding="32FC1",
                                                is_bigendian=0, step=4 * width, data=depth),
                    T["sensor_msgs/msg/CameraInfo"](header=hdr, height=height, width=width,
                                                     distortion_model="plumb_bob", d=np.zeros(5), k=k,
                                                     r=np.eye(3).reshape(-1), p=p, binning_x=0, binning_y=0,
                                                     roi=roi))
            for c, m in zip(conns, msgs):
                w.write(c, ns, ts.serialize_cdr(m, c.msgtype))


def scan_seconds(bag: Path, repeats: int) -> list[float]:
    uri = f"rosbag:{bag}?image={TOPICS[0]}&depth={TOPICS[1]}&info={TOPICS[2]}&sparse=uniform:0.01"
    out = []
    for r in range(repeats):
        stamp = time.time_ns() + r
        for f in bag.iterdir():
            os.utime(f, ns=(stamp, stamp))  # a changed bag: the source scans it again
        t0 = time.perf_counter()
        with open_source(uri) as src:
            out.append(time.perf_counter() - t0)
            n = len(src)
    print(f"frames paired: {n}")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python tools/rosbag_scan_speed.py", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--size", default="240x320", help="HxW of the images (default %(default)s)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--bag", default=None, help="bag folder to reuse or create (default: a temporary one)")
    args = p.parse_args(argv)
    h, w = (int(v) for v in args.size.lower().split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(args.bag) if args.bag else Path(tmp) / "bag"
        if not bag.exists():
            t0 = time.perf_counter()
            write_bag(bag, args.frames, h, w)
            print(f"wrote {bag} ({args.frames} frames, {h}x{w}) in {time.perf_counter() - t0:.1f} s")
        size = sum(f.stat().st_size for f in bag.iterdir())
        times = scan_seconds(bag, args.repeats)
    print(f"bag {size / 2**20:.0f} MiB; open (stamp scan) s: {', '.join(f'{t:.2f}' for t in times)}; "
          f"median {float(np.median(times)):.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
