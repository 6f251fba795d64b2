"""ROS sensor messages <-> arrays: what the `rosbag:` reader decodes and the rosbag writer builds.

Messages are the `rosbags` typestore's own objects (ROS 1 and ROS 2 stores alike: ROS 1's CameraInfo spells
K/D, ROS 2's k/d; ROS 1's Header has a seq). Accepted encodings:
- colour: Image rgb8, bgr8, rgba8, bgra8, mono8; CompressedImage jpeg/png (any format string whose codec OpenCV
  decodes, e.g. "bgr8; jpeg compressed bgr8").
- depth: Image 16UC1 (millimetres) or 32FC1 (metres; NaN, inf and negatives become 0 = none); CompressedImage
  "16UC1; compressedDepth png" and "32FC1; compressedDepth png" (image_transport's compressed_depth plugin: a
  12-byte config header, then a 16-bit PNG; for 32FC1 the PNG holds quantised inverse depth,
  depth = A / (v − B) with A, B from the header, v = 0 none).
- PointCloud2 with float32/float64 x, y, z fields; LaserScan (ranges outside [range_min, range_max] dropped).
Anything else is refused with the topic, the encoding found and the accepted ones.
"""
from __future__ import annotations

import struct
from typing import Any

import cv2
import numpy as np

from .source import SourceError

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
_POINT_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}  # PointField datatypes
_PNG = b"\x89PNG\r\n\x1a\n"
_DEPTH_HEADER = 12  # compressed_depth_image_transport's ConfigHeader: int32 format, float32 depthParam[2]


def stamp_of(msg: Any) -> float:
    """The header stamp in seconds."""
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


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
    """float32 H×W metres, 0 = none."""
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


def camera_info(msg: Any) -> dict[str, Any]:
    """K (3×3 float64), distortion coefficients, model and the image size the calibration is for."""
    k = getattr(msg, "k", None)
    k = msg.K if k is None else k
    d = getattr(msg, "d", None)
    d = msg.D if d is None else d
    return {"K": np.asarray(k, np.float64).reshape(3, 3), "D": np.asarray(d, np.float64).reshape(-1),
            "model": msg.distortion_model, "height": int(msg.height), "width": int(msg.width)}


def cloud_points(msg: Any, topic: str) -> np.ndarray:
    """N×3 float64 x, y, z of a PointCloud2 (non-finite points dropped)."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise SourceError(f"topic {topic}: PointCloud2 without field(s) {', '.join(missing)} "
                          f"(has {', '.join(fields) or 'none'})")
    if any(fields[n].datatype not in (7, 8) for n in "xyz"):
        raise SourceError(f"topic {topic}: PointCloud2 x/y/z datatypes "
                          f"{[fields[n].datatype for n in 'xyz']}; accepted: 7 (FLOAT32), 8 (FLOAT64)")
    order = ">" if msg.is_bigendian else "<"
    dt = np.dtype({"names": list("xyz"), "formats": [order + _POINT_TYPES[fields[n].datatype] for n in "xyz"],
                   "offsets": [fields[n].offset for n in "xyz"], "itemsize": msg.point_step})
    data = np.asarray(msg.data, np.uint8)
    rows = data[:msg.row_step * msg.height].reshape(msg.height, msg.row_step)[:, :msg.width * msg.point_step]
    pts = np.ascontiguousarray(rows).view(dt).reshape(-1)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
    return xyz[np.isfinite(xyz).all(axis=1)]


def scan_arrays(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(angles, ranges) of a LaserScan; ranges outside [range_min, range_max] become 0 (no return)."""
    r = np.asarray(msg.ranges, np.float64)
    angles = msg.angle_min + msg.angle_increment * np.arange(r.size)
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
                    D: np.ndarray | None = None, model: str = "plumb_bob") -> Any:
    K = np.asarray(K, np.float64)
    P = np.concatenate([K, np.zeros((3, 1))], axis=1)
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
