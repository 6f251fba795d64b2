"""The ROS bag format: sensor messages <-> arrays (what the `rosbag:` reader, readers/rosbag.py, decodes) and
`RosbagWriter` (`proxytta record --format rosbag`).

Messages are the `rosbags` typestore's own objects (ROS 1 and ROS 2 stores alike: ROS 1's CameraInfo spells
K/D/P, ROS 2's k/d/p; ROS 1's Header has a seq). Accepted encodings:
- colour: Image rgb8, bgr8, rgba8, bgra8, mono8; CompressedImage jpeg/png (any format string whose codec OpenCV
  decodes, e.g. "bgr8; jpeg compressed bgr8").
- depth: Image 16UC1 (millimetres, 0 = none) or 32FC1 (metres; NaN (REP 118), inf, 0 and negatives = none);
  CompressedImage "16UC1; compressedDepth png" and "32FC1; compressedDepth png" (image_transport's
  compressed_depth plugin: a 12-byte config header, then a 16-bit PNG; for 32FC1 the PNG holds quantised
  inverse depth, depth = A / (v − B) with A, B from the header, v = 0 none).
- PointCloud2: x, y, z FLOAT32 or FLOAT64 at any offsets, any point_step (extra fields such as intensity, ring,
  t are skipped), organised (height > 1) or not, rows padded (row_step ≥ width · point_step), either byte
  order; non-finite points dropped. LaserScan: ranges outside [range_min, range_max], NaN and ±inf dropped.
Anything else is refused with the topic, what was found and what is accepted.

Every message the kit reads starts with a std_msgs/Header, so `raw_stamp` reads the stamp off the serialised
bytes (ROS 1: seq, then sec, nsec; ROS 2 CDR: a 4-byte encapsulation header, then sec, nanosec) without
decoding an image payload.
"""
from __future__ import annotations

import logging
import os
import shutil
import struct
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .atomic import fsync_dir, make_durable, pid_alive
from .frame import Frame
from .source import SourceError, encode_query

log = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
CLOUD = "sensor_msgs/msg/PointCloud2"
SCAN = "sensor_msgs/msg/LaserScan"

COLOUR_ENCODINGS = {"rgb8": (3, None), "bgr8": (3, cv2.COLOR_BGR2RGB), "rgba8": (4, cv2.COLOR_RGBA2RGB),
                    "bgra8": (4, cv2.COLOR_BGRA2RGB), "mono8": (1, cv2.COLOR_GRAY2RGB)}
DEPTH_ENCODINGS = {"16UC1": (np.uint16, 1e-3), "32FC1": (np.float32, 1.0)}  # dtype, metres per unit
ACCEPTED_COLOUR = "Image " + ", ".join(COLOUR_ENCODINGS) + "; CompressedImage jpeg or png"
ACCEPTED_DEPTH = "Image 16UC1 (mm) or 32FC1 (m); CompressedImage 16UC1/32FC1 compressedDepth png"
FLOAT32, FLOAT64 = 7, 8  # PointField datatypes x, y, z may have
_POINT_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}  # PointField datatypes
_PNG = b"\x89PNG\r\n\x1a\n"
_DEPTH_HEADER = 12  # compressed_depth_image_transport's ConfigHeader: int32 format, float32 depthParam[2]


def stamp_of(msg: Any) -> float:
    """The header stamp in seconds."""
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def raw_stamp(raw: Any, ros2: bool) -> float:
    """The header stamp in seconds of a serialised message (ROS 1 or ROS 2 CDR), its payload left undecoded."""
    if ros2:
        order = "<" if raw[1] == 1 else ">"  # CDR encapsulation: 0x0001 little-endian, 0x0000 big-endian
        sec, nsec = struct.unpack_from(order + "iI", raw, 4)
    else:
        sec, nsec = struct.unpack_from("<II", raw, 4)  # after the uint32 seq
    return sec + 1e-9 * nsec


def image_kind(msgtype: str, msg: Any) -> str | None:
    """'colour', 'depth' or None (an encoding the kit cannot use) for an Image / CompressedImage message."""
    if msgtype == IMAGE:
        return "colour" if msg.encoding in COLOUR_ENCODINGS else "depth" if msg.encoding in DEPTH_ENCODINGS else None
    fmt = msg.format.lower()
    if "compresseddepth" in fmt:
        return "depth" if fmt.split(";")[0].strip() in ("16uc1", "32fc1") and "rvl" not in fmt else None
    return "colour" if any(c in fmt for c in ("jpeg", "jpg", "png")) else None


def encoding_of(msgtype: str, msg: Any) -> str:
    return msg.encoding if msgtype == IMAGE else msg.format


def _raw_image(msg: Any, dtype: Any, channels: int) -> np.ndarray:
    """H×W(×C) view of an Image's rows, honouring step (row padding) and is_bigendian."""
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = msg.width * channels * dt.itemsize
    data = np.asarray(msg.data, np.uint8)
    if msg.step < row or data.size < msg.step * msg.height:
        raise SourceError(f"{msg.width}×{msg.height} image: step {msg.step} and {data.size} bytes are too few "
                          f"for {channels} channel(s) of {dt.itemsize} byte(s)")
    rows = data[:msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    img = np.ascontiguousarray(rows).view(dt).reshape(msg.height, msg.width, channels)
    return img[:, :, 0] if channels == 1 else img


def _decoded(data: Any, topic: str, what: str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(bytes(data), np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SourceError(f"topic {topic}: a {what} OpenCV cannot decode ({len(data)} bytes)")
    return img


def colour(msgtype: str, msg: Any, topic: str) -> np.ndarray:
    """uint8 H×W×3 RGB."""
    if image_kind(msgtype, msg) != "colour":
        raise SourceError(f"topic {topic}: encoding '{encoding_of(msgtype, msg)}' is not a colour image the kit "
                          f"reads (accepted: {ACCEPTED_COLOUR})")
    if msgtype == IMAGE:
        channels, conversion = COLOUR_ENCODINGS[msg.encoding]
        img = _raw_image(msg, np.uint8, channels)
        return np.ascontiguousarray(img) if conversion is None else cv2.cvtColor(img, conversion)
    img = _decoded(msg.data, topic, "compressed image")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)


def depth(msgtype: str, msg: Any, topic: str) -> np.ndarray:
    """float32 H×W metres, 0 = none (NaN, the REP 118 no-data value of 32FC1, and 0 alike)."""
    if image_kind(msgtype, msg) != "depth":
        raise SourceError(f"topic {topic}: encoding '{encoding_of(msgtype, msg)}' is not a depth image the kit "
                          f"reads (accepted: {ACCEPTED_DEPTH})")
    if msgtype == IMAGE:
        dtype, scale = DEPTH_ENCODINGS[msg.encoding]
        d = _raw_image(msg, dtype, 1).astype(np.float32) * np.float32(scale)
    else:
        raw = bytes(msg.data)
        at = raw.find(_PNG)
        if at < 0:
            raise SourceError(f"topic {topic}: compressedDepth message without a PNG ({msg.format!r})")
        v = _decoded(raw[at:], topic, "compressedDepth PNG")
        if v.dtype != np.uint16 or v.ndim != 2:
            raise SourceError(f"topic {topic}: compressedDepth PNG is {v.dtype} {v.shape}, expected 16-bit grey")
        if msg.format.split(";")[0].strip().upper() == "16UC1":
            d = v.astype(np.float32) * np.float32(1e-3)
        else:
            if at < _DEPTH_HEADER:
                raise SourceError(f"topic {topic}: 32FC1 compressedDepth without its quantisation header")
            a, b = struct.unpack("<ff", raw[at - 8:at])
            with np.errstate(divide="ignore", invalid="ignore"):
                d = np.where(v > 0, a / (v.astype(np.float32) - b), 0).astype(np.float32)
    d[~np.isfinite(d) | (d < 0)] = 0
    return d


def _field(msg: Any, name: str) -> Any:
    value = getattr(msg, name.lower(), None)  # ROS 2 spells k, d, p; ROS 1 K, D, P
    return getattr(msg, name.upper()) if value is None else value


def camera_info(msg: Any) -> dict[str, Any]:
    """K (3×3), P (3×4), distortion coefficients D, model and the image size the calibration is for."""
    return {"K": np.asarray(_field(msg, "k"), np.float64).reshape(3, 3),
            "P": np.asarray(_field(msg, "p"), np.float64).reshape(3, 4),
            "D": np.asarray(_field(msg, "d"), np.float64).reshape(-1),
            "model": msg.distortion_model, "height": int(msg.height), "width": int(msg.width)}


def cloud_points(msg: Any, topic: str) -> np.ndarray:
    """N×3 float64 x, y, z of a PointCloud2 (non-finite points dropped)."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    where = f"topic {topic}: PointCloud2"
    if missing:
        raise SourceError(f"{where} without field(s) {', '.join(missing)} (has {', '.join(fields) or 'none'})")
    if any(fields[n].datatype not in (FLOAT32, FLOAT64) for n in "xyz"):
        raise SourceError(f"{where} x/y/z datatypes {[fields[n].datatype for n in 'xyz']}; accepted: "
                          f"{FLOAT32} (FLOAT32), {FLOAT64} (FLOAT64)")
    h, w, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    end = max(fields[n].offset + (4 if fields[n].datatype == FLOAT32 else 8) for n in "xyz")
    if step < end:
        raise SourceError(f"{where} point_step {step} is shorter than its x/y/z fields (they end at byte {end})")
    if h and w and row < w * step:
        raise SourceError(f"{where} row_step {row} is shorter than width {w} × point_step {step}")
    data = np.asarray(msg.data, np.uint8)
    need = (h - 1) * row + w * step if h and w else 0  # the last row's padding may be left out
    if data.size < need:
        raise SourceError(f"{where} of {w}×{h} points (point_step {step}, row_step {row}) needs {need} data "
                          f"bytes, has {data.size}")
    if not need:
        return np.zeros((0, 3))
    order = ">" if msg.is_bigendian else "<"
    dt = np.dtype({"names": list("xyz"), "formats": [order + _POINT_TYPES[fields[n].datatype] for n in "xyz"],
                   "offsets": [fields[n].offset for n in "xyz"], "itemsize": end})
    pts = np.ndarray((h, w), dt, buffer=data, strides=(row, step)).reshape(-1)  # a view: rows, padding skipped
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
    return xyz[np.isfinite(xyz).all(axis=1)]


def scan_arrays(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(angles, ranges) of a LaserScan; ranges outside [range_min, range_max], NaN and ±inf become 0 (no return)."""
    r = np.asarray(msg.ranges, np.float64)
    angles = msg.angle_min + msg.angle_increment * np.arange(r.size)
    with np.errstate(invalid="ignore"):
        r = np.where(np.isfinite(r) & (r >= msg.range_min) & (r <= msg.range_max), r, 0.0)
    return angles, r


# -- building messages (the writer, and bags made in tests) -------------------------------------------------
def header(typestore: Any, t: float, frame_id: str, seq: int = 0) -> Any:
    types = typestore.types
    sec = int(np.floor(t))
    stamp = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)
    if "seq" in dict(typestore.fielddefs["std_msgs/msg/Header"][1]):
        return types["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def image_msg(typestore: Any, hdr: Any, img: np.ndarray, encoding: str) -> Any:
    """An Image of `img` (H×W×C uint8 for colour encodings, H×W uint16 / float32 for depth)."""
    a = np.ascontiguousarray(img)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    h, w = a.shape[:2]
    return typestore.types[IMAGE](header=hdr, height=h, width=w, encoding=encoding, is_bigendian=0,
                                  step=a.nbytes // h, data=a.reshape(-1).view(np.uint8))


def camera_info_msg(typestore: Any, hdr: Any, K: np.ndarray, height: int, width: int,
                    D: np.ndarray | None = None, model: str = "plumb_bob", P: np.ndarray | None = None) -> Any:
    """A CameraInfo; P defaults to [K | 0] (no rectification), D to zeros."""
    K = np.asarray(K, np.float64)
    P = np.concatenate([K, np.zeros((3, 1))], axis=1) if P is None else np.asarray(P, np.float64)
    D = np.zeros(5) if D is None else np.asarray(D, np.float64)
    names = dict(typestore.fielddefs[CAMERA_INFO][1])
    keys = ("d", "k", "r", "p") if "k" in names else ("D", "K", "R", "P")
    roi = typestore.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                              do_rectify=False)
    return typestore.types[CAMERA_INFO](header=hdr, height=height, width=width, distortion_model=model,
                                        binning_x=0, binning_y=0, roi=roi,
                                        **dict(zip(keys, (D, K.reshape(-1), np.eye(3).reshape(-1), P.reshape(-1)))))


def cloud_msg(typestore: Any, hdr: Any, points: np.ndarray) -> Any:
    """A dense PointCloud2 of float32 x, y, z."""
    pts = np.ascontiguousarray(np.asarray(points, "<f4").reshape(-1, 3))
    field = typestore.types["sensor_msgs/msg/PointField"]
    fields = [field(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
    return typestore.types[CLOUD](header=hdr, height=1, width=len(pts), fields=fields, is_bigendian=False,
                                  point_step=12, row_step=12 * len(pts), data=pts.reshape(-1).view(np.uint8),
                                  is_dense=True)


# -- `proxytta record --format rosbag` ------------------------------------------------------------------------
FRAME_ID = "camera_color_optical_frame"
TOPICS = {"image": "/camera/color/image_raw", "info": "/camera/color/camera_info", "depth": "/camera/depth/image",
          "sparse_image": "/proxytta/sparse"}
SPARSE_TOPIC = TOPICS["sparse_image"]  # `data info` recognises the kit's own sparse input by this name
PARTIAL = ".partial-"
_OPEN: set[Path] = set()  # partial folders this process's open writers are writing


def _no_data_as_nan(depth: np.ndarray) -> np.ndarray:
    """32FC1 metres with NaN where there is no depth (REP 118; depth_image_proc draws 0 at the camera's origin)."""
    d = np.asarray(depth, np.float32)
    return np.where(d > 0, d, np.float32(np.nan)).astype(np.float32)


def clean_partials(path: Path) -> list[Path]:
    """Remove the `.NAME.partial-PID` folders that killed writers of `path` left: those of processes that are
    gone, and this process's own pid's when no writer of this process has it open (a dead process whose pid
    this one now has). A live other process's folder is refused: two recordings to one path."""
    removed = []
    for tmp in sorted(path.parent.glob(f".{path.name}{PARTIAL}*")):
        pid = tmp.name[len(path.name) + 1 + len(PARTIAL):]
        if not pid.isdigit() or tmp.resolve() in _OPEN:
            continue
        if int(pid) != os.getpid() and pid_alive(int(pid)):
            raise SourceError(f"'{path}': process {pid} is recording to it ({tmp.name}); choose another --out "
                              f"(or, if process {pid} is no recorder, remove {tmp})")
        shutil.rmtree(tmp, ignore_errors=True)
        log.info("removed %s, left by a recording that was killed", tmp)
        removed.append(tmp)
    return removed


class RosbagWriter:
    """Frames into a ROS 2 bag folder (MCAP storage), written with `rosbags`; use as a context manager.
    `count`: frames written.

    Topics (sensor_msgs, header stamp = frame.t, frame_id FRAME_ID; bag time = the stamp in ns, kept
    non-decreasing): TOPICS["image"] Image rgb8 (lossless); TOPICS["info"] CameraInfo, K of the frame, P = [K|0],
    no distortion (the frames are what the kit uses); TOPICS["depth"] Image 32FC1 metres, registered: the dense
    depth (frames that have one); TOPICS["sparse_image"] Image 32FC1 metres: the sparse input as the source gave
    it. No data is NaN in both (REP 118). Bag format version 9 with the message definitions embedded (the
    layout ros2 bag and Foxglove read); it comes back through `uri`. The bag is written into a hidden folder
    `.OUT.partial-PID` beside OUT and renamed to OUT on close, so OUT is either a complete bag or absent; the
    folders of killed writers are removed when the next writer of OUT starts (`clean_partials`)."""

    def __init__(self, path: str | Path, *, sensor_meta: dict[str, Any] | None = None):
        try:
            from rosbags.rosbag2 import StoragePlugin, Writer
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise SourceError("recording a ROS bag needs the rosbags package (pip install 'proxytta-edge[ros]')") from None
        self.path = Path(path).expanduser()
        if self.path.exists():
            raise SourceError(f"'{self.path}' already exists; a bag is written to a new path")
        clean_partials(self.path)
        self._tmp_parent = self.path.parent / f".{self.path.name}{PARTIAL}{os.getpid()}"
        self._tmp_parent.mkdir(parents=True)
        _OPEN.add(self._tmp_parent.resolve())
        try:
            self.typestore = get_typestore(Stores.LATEST)
            self._writer = Writer(self._tmp_parent / self.path.name, version=9, storage_plugin=StoragePlugin.MCAP)
            for key, value in (sensor_meta or {}).items():
                self._writer.set_custom_data(f"proxytta.{key}", str(value))
            self._writer.open()
        except BaseException:
            self._discard()
            raise
        self._conns: dict[str, Any] = {}
        self.count = 0
        self._last_ns = 0
        self._closed = False

    def _discard(self) -> None:
        _OPEN.discard(self._tmp_parent.resolve())
        shutil.rmtree(self._tmp_parent, ignore_errors=True)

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
        hdr = header(ts, ns * 1e-9, FRAME_ID)
        self._put("image", image_msg(ts, hdr, frame.rgb, "rgb8"), ns)
        self._put("info", camera_info_msg(ts, hdr, frame.K, frame.height, frame.width), ns)
        if frame.gt is not None:
            self._put("depth", image_msg(ts, hdr, _no_data_as_nan(frame.gt), "32FC1"), ns)
        self._put("sparse_image", image_msg(ts, hdr, _no_data_as_nan(frame.sparse), "32FC1"), ns)
        self.count += 1
        return True

    @property
    def uri(self) -> str:
        """The `rosbag:` URI that reads the recording back (its sparse input as recorded)."""
        return recorded_uri(str(self.path), has_depth="depth" in self._conns)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._writer.close()
        bag = self._tmp_parent / self.path.name
        make_durable(list(bag.iterdir()), bag)  # durable before the rename makes them the recording
        os.replace(bag, self.path)
        fsync_dir(self.path.parent)
        self._discard()

    def __enter__(self) -> "RosbagWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def recorded_uri(path: str, has_depth: bool = True) -> str:
    """The `rosbag:` URI of a bag this writer made: its colour, depth, CameraInfo and sparse topics."""
    keys = {k: TOPICS[k] for k in ("image", "depth", "info", "sparse_image") if k != "depth" or has_depth}
    return f"rosbag:{path}?{encode_query(keys)}"
