"""How far a TUM sequence's colour image and depth image disagree because they were taken at different times.

Kinect v1 streams are not synchronised: TUM pairs each rgb with the nearest depth (up to 20 ms apart). While the
camera turns, the depth then shows the scene from a slightly different direction than the image. From the mocap
trajectory (groundtruth.txt) this prints the camera rotation between each pair's two time stamps and the image
shift it causes near the centre, in pixels at the given width (rotation angle × fx; translation is ignored, it is
millimetres here). An image branch can only locate a depth edge to within this shift.

    python tools/rgb_depth_offset.py ../shared/data/real/tum_fr1_rpy_late --width 320
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from scipy.spatial.transform import Rotation

from proxytta_edge.adapters.readers.tum import CAMERAS, camera_of
from proxytta_edge.adapters.source import SourceURI, open_source


def rotation_at(gt: np.ndarray, stamp: float) -> np.ndarray:
    """The camera rotation of the mocap sample nearest `stamp` (mocap runs at 100 Hz)."""
    row = gt[int(np.argmin(np.abs(gt[:, 0] - stamp)))]
    return Rotation.from_quat(row[4:8]).as_matrix()  # TUM: stamp tx ty tz qx qy qz qw (scalar last)


def offsets_px(folder: str, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(per pair: |rgb stamp − depth stamp| in ms, image shift in pixels at `width`)."""
    path = Path(folder) / "groundtruth.txt"
    if not path.is_file():
        raise SystemExit(f"{folder}: no groundtruth.txt (the mocap trajectory is needed)")
    gt = np.loadtxt(path, comments="#", ndmin=2)
    src = open_source(f"tum:{folder}")
    fx = CAMERAS[camera_of(SourceURI.parse(f"tum:{folder}"), Path(folder))][0][0] * width / 640.0
    dts, shifts = [], []
    for rec in src.records:
        r = rotation_at(gt, rec["rgb_stamp"]).T @ rotation_at(gt, rec["depth_stamp"])
        angle = float(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))
        dts.append(1000.0 * rec["depth_dt"])
        shifts.append(angle * fx)
    return np.array(dts), np.array(shifts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python tools/rgb_depth_offset.py", description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", help="TUM sequence folders (with rgb.txt, depth.txt, groundtruth.txt)")
    p.add_argument("--width", type=int, default=320, help="image width the shift is given at (default 320)")
    args = p.parse_args(argv)
    print(f"{'sequence':40s} pairs  dt ms mean  shift px at width {args.width}: mean  median  p90   max")
    for folder in args.folders:
        dt, px = offsets_px(folder, args.width)
        print(f"{Path(folder).name:40s} {len(px):5d}  {dt.mean():10.1f}  {px.mean():29.2f} {np.median(px):7.2f} "
              f"{np.percentile(px, 90):5.2f} {px.max():5.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
