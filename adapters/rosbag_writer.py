"""`proxytta record --format rosbag`: Frames into a ROS 2 bag folder (MCAP storage), written with `rosbags`.

Topics (sensor_msgs, header stamp = frame.t, frame_id "camera_color_optical_frame"; bag time = the stamp in ns,
kept non-decreasing):
  /camera/color/image_raw      Image rgb8 (lossless)
  /camera/color/camera_info    CameraInfo: K of the frame, no distortion (the frames are what the kit uses)
  /camera/depth/image          Image 32FC1 metres, registered: the dense depth (frames that have one)
  /proxytta/sparse             Image 32FC1 metres, 0 = none: the sparse input as the source gave it
Bag format version 9 with the message definitions embedded (the layout ros2 bag and Foxglove read); it comes
back through `RosbagWriter.uri`. The bag is written into a hidden folder beside OUT and renamed to OUT on close,
so OUT is either a complete bag or absent.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from . import rosbag_msgs as rm
from .atomic import fsync_dir
from .frame import Frame
from .source import SourceError, encode_query

FRAME_ID = "camera_color_optical_frame"
TOPICS = {"image": "/camera/color/image_raw", "info": "/camera/color/camera_info", "depth": "/camera/depth/image",
          "sparse_image": "/proxytta/sparse"}


class RosbagWriter:
    """Write Frames to a ROS 2 / MCAP bag folder; use as a context manager. `count`: frames written."""

    def __init__(self, path: str | Path, *, sensor_meta: dict[str, Any] | None = None):
        try:
            from rosbags.rosbag2 import StoragePlugin, Writer
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise SourceError("recording a ROS bag needs the rosbags package (pip install 'proxytta-edge[ros]')") from None
        self.path = Path(path).expanduser()
        if self.path.exists():
            raise SourceError(f"'{self.path}' already exists; a bag is written to a new path")
        self._tmp_parent = self.path.parent / f".{self.path.name}.partial-{os.getpid()}"
        self._tmp_parent.mkdir(parents=True)
        self.typestore = get_typestore(Stores.LATEST)
        self._writer = Writer(self._tmp_parent / self.path.name, version=9, storage_plugin=StoragePlugin.MCAP)
        for key, value in (sensor_meta or {}).items():
            self._writer.set_custom_data(f"proxytta.{key}", str(value))
        self._writer.open()
        self._conns: dict[str, Any] = {}
        self.count = 0
        self._last_ns = 0
        self._closed = False

    def _conn(self, key: str, msgtype: str) -> Any:
        if key not in self._conns:
            self._conns[key] = self._writer.add_connection(TOPICS[key], msgtype, typestore=self.typestore)
        return self._conns[key]

    def _put(self, key: str, msg: Any, ns: int) -> None:
        msgtype = msg.__msgtype__
        self._writer.write(self._conn(key, msgtype), ns, self.typestore.serialize_cdr(msg, msgtype))

    def write(self, frame: Frame) -> bool:
        if self._closed:
            raise SourceError(f"bag '{self.path}' is closed")
        frame.validate()
        ns = max(self._last_ns, int(round(frame.t * 1e9)))
        self._last_ns = ns
        ts = self.typestore
        hdr = rm.header(ts, ns * 1e-9, FRAME_ID)
        self._put("image", rm.image_msg(ts, hdr, frame.rgb, "rgb8"), ns)
        self._put("info", rm.camera_info_msg(ts, hdr, frame.K, frame.height, frame.width), ns)
        if frame.gt is not None:
            self._put("depth", rm.image_msg(ts, hdr, frame.gt.astype(np.float32), "32FC1"), ns)
        self._put("sparse_image", rm.image_msg(ts, hdr, frame.sparse.astype(np.float32), "32FC1"), ns)
        self.count += 1
        return True

    @property
    def uri(self) -> str:
        """The `rosbag:` URI that reads the recording back (its sparse input as recorded)."""
        keys = {k: TOPICS[k] for k in ("image", "depth", "info", "sparse_image") if k in self._conns or k != "depth"}
        return f"rosbag:{self.path}?{encode_query(keys)}"

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._writer.close()
        bag = self._tmp_parent / self.path.name
        for f in bag.iterdir():  # durable before the rename makes them the recording
            fd = os.open(f, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(bag)
        os.replace(bag, self.path)
        fsync_dir(self.path.parent)
        shutil.rmtree(self._tmp_parent, ignore_errors=True)

    def __enter__(self) -> "RosbagWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
