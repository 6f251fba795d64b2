"""`rosbag:PATH?image=TOPIC&depth=TOPIC&info=TOPIC[&cloud=TOPIC|scan=TOPIC&extrinsics=FILE][&tolerance=S][&rectified=1|0]`

PATH: a ROS 1 `.bag`, a ROS 2 bag folder (metadata.yaml with sqlite3 or MCAP storage), a plain `.mcap` or `.db3`
file, read with `rosbags` (pure Python, no ROS install). Without topic keys, `proxytta data info rosbag:PATH`
lists the bag's usable topics and prints a URI to start from. Messages are decoded by ../rosbag_io.py (the
format's one module: messages and the writer).

Keys (besides frames, size, sparse, seed, trial and the corruptions every source takes):
- `image` (required): the colour topic (Image or CompressedImage); its header stamps are the frames' times and
  order (t = header stamp, s).
- `depth`: a depth image registered to the colour image (same size, e.g. RealSense's aligned_depth_to_color):
  the dense ground truth, and what `sparse=` samples from when there is no measured sparse input.
- `info`: CameraInfo, checked against the image size; or give `fx, fy, cx, cy` instead. A rectified image
  topic (`rectified=1`; by default when the topic's name says so: image_rect, image_rect_color, .../rect/...)
  has the intrinsics of P[:3,:3]; a raw one (`rectified=0`, e.g. image_raw) those of K, and when its D is not
  zero the colour image, the depth (nearest) and the sparse image (each point moved) are undistorted with K
  and D (plumb_bob, rational_polynomial, equidistant; another model with D ≠ 0 is refused). A P[:3,:3] that
  differs from K is logged at open, saying which one is used.
- `cloud` (PointCloud2) or `scan` (LaserScan), with `extrinsics=FILE` (the 4×4 T_cam_from_sensor of the paired
  sources, adapters/projection.py; from the cloud's / scan's frame to the camera's optical frame): projected
  into the camera with the frame's intrinsics as the sparse input (sparse=native, the default then).
- `sparse_image`: a depth image topic that already is the sparse input (what `proxytta record --format rosbag`
  writes), the default sparse input when given.
- `tolerance` (s, default 0.02): the partners of a colour frame are the messages nearest in header stamp and
  less than this apart (depth and sparse images one-to-one, like TUM's associate.py; clouds and scans may pair
  with several frames; CameraInfo: the nearest, any distance). A colour frame without a partner on a topic it
  needs is left out, counted per topic in `unmatched` (logged at open, and in `info()`).

Opening reads the chosen topics once to index their stamps (no image is kept; a process that opens the same
unchanged bag again, as replay does per trial, reuses the index); frames are decoded when asked for, each with
one seek into the bag. The index pass reads the stamps off the serialised headers (`rosbag_io.raw_stamp`); of
the image topics only each connection's first message is decoded, to check its encoding. meta: image_stamp,
depth_stamp / cloud_stamp / ... and their dt, distortion, distortion_model, rectified, intrinsics ("P" or
"K"), undistorted, frame_id.
"""
from __future__ import annotations

import logging
import re
import threading
from contextlib import suppress
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .. import rosbag_io as rm
from ..frame import Frame
from ..projection import load_extrinsics, project_points, project_scan, transform_points
from ..source import RecordedSource, SourceError, SourceURI, encode_query
from .common import K_QUERY_KEYS, K_from_query, check_K, check_query
from .tum import associate

log = logging.getLogger(__name__)

TOPIC_KEYS = ("image", "depth", "info", "cloud", "scan", "sparse_image")
DEFAULT_TOLERANCE = 0.02  # s
NEEDS_EXTRINSICS = ("cloud", "scan")
UNDISTORTED_MODELS = ("plumb_bob", "rational_polynomial", "equidistant")  # OpenCV's models of CameraInfo
_RECTIFIED_NAME = re.compile(r"(^|[/_])rect(ified)?([/_]|$)")
_WARNED: set[str] = set()  # URIs whose P ≠ K warning this process gave (replay opens a source per trial)


def _calibration_key(info: dict[str, Any]) -> tuple:
    return tuple(info[k].tobytes() for k in ("K", "P", "D")) + (info["model"],)


def _fxy(m: np.ndarray) -> str:
    return f"fx {m[0, 0]:g}, fy {m[1, 1]:g}, cx {m[0, 2]:g}, cy {m[1, 2]:g}"


def rectified_by_name(topic: str) -> bool:
    """Whether an image topic's name says it is rectified (image_rect, image_rect_color, .../rect/...)."""
    return bool(_RECTIFIED_NAME.search(topic))


def _bag_path(uri: SourceURI) -> Path:
    p = Path(uri.path).expanduser()
    if not p.exists():
        raise SourceError(f"{uri.raw}: '{p}' does not exist (expected a .bag file, a ROS 2 bag folder or a .mcap file)")
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        mcaps = sorted(p.glob("*.mcap"))
        if len(mcaps) == 1:  # a folder that lost its metadata.yaml: its one MCAP file is the bag
            return mcaps[0]
        raise SourceError(f"{uri.raw}: folder '{p}' has no metadata.yaml (not a ROS 2 bag folder)")
    return p


def open_bag(uri: SourceURI) -> Any:
    """An open rosbags AnyReader for PATH; one-line SourceErrors for what it refuses."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise SourceError(f"{uri.raw}: reading ROS bags needs the rosbags package "
                          "(pip install 'proxytta-edge[ros]')") from None
    path = _bag_path(uri)
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError) as exc:
        raise SourceError(f"{uri.raw}: cannot read '{path}' as a ROS bag: {' '.join(str(exc).split())}") from None
    return reader


def _first(reader: Any, conns: list) -> Any:
    for conn, _, raw in reader.messages(connections=conns):
        return reader.deserialize(raw, conn.msgtype)
    return None


def list_topics(reader: Any) -> list[dict[str, Any]]:
    """The bag's image / depth / CameraInfo / cloud / scan topics: kind, type, encoding, count, rate."""
    duration = max(reader.duration, 1) * 1e-9
    out = []
    for name, info in reader.topics.items():
        mt, kind, encoding = info.msgtype, None, ""
        if mt in (rm.IMAGE, rm.COMPRESSED) and info.msgcount:
            msg = _first(reader, info.connections)
            kind, encoding = rm.image_kind(mt, msg) or "image (unusable)", rm.encoding_of(mt, msg)
            if kind == "depth" and name == rm.SPARSE_TOPIC:  # what `record --format rosbag` wrote: sparse input
                kind = "sparse"
        elif mt in (rm.CAMERA_INFO, rm.CLOUD, rm.SCAN):
            kind = {rm.CAMERA_INFO: "info", rm.CLOUD: "cloud", rm.SCAN: "scan"}[mt]
        if kind:
            out.append({"topic": name, "kind": kind, "type": mt, "encoding": encoding, "count": info.msgcount,
                        "rate_hz": (info.msgcount - 1) / duration if info.msgcount > 1 else 0.0})
    return out


def _pick(topics: list[dict[str, Any]], kind: str, prefer: tuple[str, ...]) -> str | None:
    names = [t["topic"] for t in topics if t["kind"] == kind]
    for word in prefer:
        for n in names:
            if word in n:
                return n
    return names[0] if names else None


def suggest_uri(path: str, topics: list[dict[str, Any]]) -> str | None:
    image = _pick(topics, "colour", ("color", "rgb", "image"))
    if image is None:
        return None
    keys = {"image": image, "depth": _pick(topics, "depth", ("aligned", "depth")),
            "info": _pick(topics, "info", (image.rsplit("/", 1)[0],)), "sparse_image": _pick(topics, "sparse", ())}
    cloud = _pick(topics, "cloud", ()) or _pick(topics, "scan", ())
    if cloud and not keys["depth"]:
        keys["cloud" if any(t["topic"] == cloud and t["kind"] == "cloud" for t in topics) else "scan"] = cloud
        keys["extrinsics"] = "T_cam_from_sensor.json"
    return f"rosbag:{path}?" + encode_query({k: v for k, v in keys.items() if v})


def describe(uri: SourceURI) -> dict[str, Any] | None:
    """`data info` without topic keys: {"text": the listing, "bag", "topics", "uri": a URI to use or None};
    None when topics are named."""
    if any(k in uri.query for k in TOPIC_KEYS):
        return None
    reader = open_bag(uri)
    try:
        topics = list_topics(reader)
        lines = [f"bag         {uri.path} ({len(reader.topics)} topics, {reader.message_count} messages, "
                 f"{reader.duration * 1e-9:.1f} s)"]
        lines += [f"  {t['kind']:<17} {t['topic']:<44} {t['count']:>6} msgs  ~{t['rate_hz']:6.1f} Hz  "
                  f"{t['type'].rsplit('/', 1)[-1]} {t['encoding']}".rstrip() for t in topics]
        if not topics:
            lines.append("  (no Image, CompressedImage, CameraInfo, PointCloud2 or LaserScan topics)")
        uri_hint = suggest_uri(uri.path, topics)
        lines.append(f"use         {uri_hint}" if uri_hint else "use         (no colour image topic: nothing to read)")
        return {"text": "\n".join(lines), "bag": uri.path, "topics": topics, "uri": uri_hint}
    finally:
        reader.close()


SCAN_CACHE = 4  # bags whose stamps this process keeps
_SCANS: dict[tuple, tuple] = {}


def _scan_key(uri: SourceURI, topics: dict[str, str]) -> tuple:
    """The bag's files with their sizes and modification times, and the topics: a changed bag is scanned anew."""
    path = _bag_path(uri).resolve()
    files = sorted(path.iterdir()) if path.is_dir() else [path]
    return (str(path), tuple((f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in files if f.is_file()),
            tuple(sorted(topics.items())))


class RosbagSource(RecordedSource):
    default_sparse = "harris"

    def __init__(self, uri: SourceURI):
        check_query(uri, (*TOPIC_KEYS, "extrinsics", "tolerance", "rectified", *K_QUERY_KEYS))
        self.uri = uri
        q = uri.query
        if "image" not in q:
            raise SourceError(f"{uri.raw}: name the colour topic with image=TOPIC (and depth=, info=, cloud=...); "
                              f"`proxytta data info rosbag:{uri.path}` lists the bag's topics")
        if not any(k in q for k in ("depth", "cloud", "scan", "sparse_image")):
            raise SourceError(f"{uri.raw}: no depth: give depth=TOPIC, cloud=TOPIC or scan=TOPIC")
        if "cloud" in q and "scan" in q:
            raise SourceError(f"{uri.raw}: give cloud= or scan=, not both")
        self.tolerance = uri.float("tolerance", DEFAULT_TOLERANCE)
        if self.tolerance <= 0:
            raise SourceError(f"{uri.raw}: tolerance must be > 0 s, got {self.tolerance:g}")
        self.T = None
        if "cloud" in q or "scan" in q:
            if "extrinsics" not in q:
                raise SourceError(f"{uri.raw}: {'cloud' if 'cloud' in q else 'scan'}= needs extrinsics=FILE, the "
                                  "4×4 T_cam_from_sensor (JSON {\"T_cam_from_sensor\": [[...]]} or a text matrix)")
            self.T = load_extrinsics(q["extrinsics"])
        self.native_sparse = any(k in q for k in ("cloud", "scan", "sparse_image"))
        self.K_query = K_from_query(uri)
        self.rectified = uri.flag("rectified", rectified_by_name(q["image"]))
        self._calib: dict[tuple, tuple[np.ndarray, dict[str, Any]]] = {}  # per calibration: K, meta
        self._maps: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # per calibration and size: remap tables
        if self.K_query is None and "info" not in q:
            raise SourceError(f"{uri.raw}: no intrinsics: give info=CAMERA_INFO_TOPIC or fx, fy, cx, cy")
        self._readers: dict[int, Any] = {}
        self._lock = threading.Lock()
        self.topics = {k: q[k] for k in TOPIC_KEYS if k in q}
        reader = self._reader()
        try:
            self._conns = self._connections(reader)
            self._index(reader)
            if self._infos and self.K_query is None:
                self._check_calibration(self._infos[0][1])
            super().__init__(uri)
        except BaseException:
            self._close_readers()
            raise

    # -- opening ---------------------------------------------------------------------------------------------
    def _reader(self) -> Any:
        """This thread's reader: sqlite3 storage may only be used by the thread that opened it."""
        tid = threading.get_ident()
        with self._lock:
            if tid not in self._readers:
                self._readers[tid] = open_bag(self.uri)
            return self._readers[tid]

    def _connections(self, reader: Any) -> dict[str, list]:
        expected = {"image": (rm.IMAGE, rm.COMPRESSED), "depth": (rm.IMAGE, rm.COMPRESSED),
                    "sparse_image": (rm.IMAGE, rm.COMPRESSED), "info": (rm.CAMERA_INFO,), "cloud": (rm.CLOUD,),
                    "scan": (rm.SCAN,)}
        have = reader.topics
        out = {}
        for key, topic in self.topics.items():
            if topic not in have:
                usable = [t["topic"] for t in list_topics(reader)]
                raise SourceError(f"{self.uri.raw}: {key}={topic}: no such topic in the bag (image, depth, info, "
                                  f"cloud and scan topics there: {', '.join(usable) or 'none'})")
            if have[topic].msgtype not in expected[key]:
                raise SourceError(f"{self.uri.raw}: {key}={topic} is a {have[topic].msgtype}; expected "
                                  f"{' or '.join(expected[key])}")
            if not have[topic].msgcount:
                raise SourceError(f"{self.uri.raw}: {key}={topic} has no messages")
            out[key] = list(have[topic].connections)
        return out

    def _index(self, reader: Any) -> None:
        """The chosen topics' stamps (one pass over the bag, or this process's earlier pass over the same
        unchanged bag: replay opens the source once per trial), then the colour frames' partners."""
        key = _scan_key(self.uri, self.topics)
        if key not in _SCANS:
            _SCANS[key] = self._scan(reader)
            while len(_SCANS) > SCAN_CACHE:
                _SCANS.pop(next(iter(_SCANS)))
        entries, self._infos = _SCANS[key]
        self._entries = entries
        self._info_stamps = np.array([s for s, _ in self._infos])
        self._pair(entries)

    def _scan(self, reader: Any) -> tuple[dict[str, list[tuple[float, int, int, int]]], list]:
        """One pass over the chosen topics: per message its header stamp and where to find it again."""
        where: dict[int, list[str]] = {}
        for key, conns in self._conns.items():
            for c in conns:
                where.setdefault(c.id, []).append(key)
        entries: dict[str, list[tuple[float, int, int, int]]] = {k: [] for k in self.topics}
        infos: list[tuple[float, dict[str, Any]]] = []
        seen: dict[tuple[int, int], int] = {}
        checked: set[int] = set()  # image connections whose encoding was checked (on their first message)
        for conn, ts, raw in reader.messages(connections=[c for cs in self._conns.values() for c in cs]):
            nth = seen.get((conn.id, ts), 0)  # several messages of one connection at one bag time
            seen[(conn.id, ts)] = nth + 1
            keys = where[conn.id]
            msg = None
            if "info" in keys or (conn.id not in checked and conn.msgtype in (rm.IMAGE, rm.COMPRESSED)):
                msg = reader.deserialize(raw, conn.msgtype)  # CameraInfo (small), or an image topic's first
                checked.add(conn.id)
                stamp = rm.stamp_of(msg)
            else:  # the payload (an image, a cloud) stays undecoded: only its stamp is needed now
                stamp = rm.raw_stamp(raw, reader.is2)
            stamp = stamp or ts * 1e-9  # a driver that leaves the stamp 0: the bag's receive time
            for key in keys:
                if key == "info":
                    infos.append((stamp, rm.camera_info(msg)))
                    continue
                if msg is not None and key in ("image", "depth", "sparse_image"):
                    self._check_kind(key, conn.msgtype, msg)
                entries[key].append((stamp, conn.id, ts, nth))
        for key in entries:
            entries[key].sort()
        return entries, infos

    def _pair(self, entries: dict[str, list[tuple[float, int, int, int]]]) -> None:
        img = np.array([e[0] for e in entries["image"]])
        keep = np.ones(img.size, bool)
        partner: dict[str, np.ndarray] = {}
        self.unmatched: dict[str, int] = {}
        for key in ("depth", "sparse_image", "cloud", "scan"):
            if key not in entries:
                continue
            other = np.array([e[0] for e in entries[key]])
            j = np.full(img.size, -1)
            if key in ("depth", "sparse_image"):  # one-to-one, greedily by the smallest difference
                for a, b in associate(img, other, self.tolerance):
                    j[a] = b
            elif other.size:
                k = np.searchsorted(other, img)
                lo, hi = np.clip(k - 1, 0, other.size - 1), np.clip(k, 0, other.size - 1)
                near = np.where(np.abs(other[lo] - img) <= np.abs(other[hi] - img), lo, hi)
                j = np.where(np.abs(other[near] - img) < self.tolerance, near, -1)
            self.unmatched[self.topics[key]] = int(np.count_nonzero(j < 0))
            keep &= j >= 0
            partner[key] = j
        self.frames_in_bag = int(img.size)
        self.records = [{"image": i, **{k: int(p[i]) for k, p in partner.items()}} for i in np.flatnonzero(keep)]
        lost = {t: n for t, n in self.unmatched.items() if n}
        if lost:
            log.warning("%s: colour frames left out for want of a partner within %g s: %s", self.uri.raw,
                        self.tolerance, ", ".join(f"{n} of {img.size} on {t}" for t, n in lost.items()))
        if not self.records:
            span = ", ".join(f"{self.topics[k]} {e[0][0]:.3f}–{e[-1][0]:.3f} s" for k, e in entries.items() if e)
            raise SourceError(f"{self.uri.raw}: no colour frame has all its partners within {self.tolerance:g} s "
                              f"(stamps: {span})")

    def _check_kind(self, key: str, msgtype: str, msg: Any) -> None:
        want = "colour" if key == "image" else "depth"
        if rm.image_kind(msgtype, msg) != want:
            accepted = rm.ACCEPTED_COLOUR if want == "colour" else rm.ACCEPTED_DEPTH
            raise SourceError(f"{self.uri.raw}: topic {self.topics[key]}: encoding '{rm.encoding_of(msgtype, msg)}' "
                              f"cannot be read as {want} (accepted: {accepted})")

    # -- reading ---------------------------------------------------------------------------------------------
    def _count(self) -> int:
        return len(self.records)

    def _message(self, key: str, j: int) -> tuple[str, Any, float]:
        stamp, conn_id, ts, nth = self._entries[key][j]
        reader = self._reader()
        conn = next(c for c in reader.connections if c.id == conn_id)
        for n, (c, _, raw) in enumerate(reader.messages(connections=[conn], start=ts, stop=ts + 1)):
            if n == nth:
                return c.msgtype, reader.deserialize(raw, c.msgtype), stamp
        raise SourceError(f"{self.uri.raw}: topic {self.topics[key]}: the message at {ts} ns is gone")

    def _check_calibration(self, info: dict[str, Any], warn: bool = True) -> None:
        """Refuse what cannot be read right, and say which intrinsics are used when P and K differ."""
        where = f"{self.uri.raw}: CameraInfo {self.topics['info']}"
        K, P = info["K"], info["P"][:, :3]
        if self.rectified:
            check_K(P, f"{where} P[:3,:3] (rectified image; give rectified=0 for a raw one)")
        else:
            check_K(K, f"{where} K")
            if info["D"].any() and info["model"] not in UNDISTORTED_MODELS:
                raise SourceError(f"{where}: distortion model '{info['model']}' with D ≠ 0 on the raw image "
                                  f"{self.topics['image']}: the kit undistorts {', '.join(UNDISTORTED_MODELS)}; "
                                  "give the rectified image topic (or rectified=1 if this one is)")
        if warn and P.any() and self.uri.raw not in _WARNED and not np.allclose(P, K, rtol=1e-6, atol=1e-6):
            _WARNED.add(self.uri.raw)
            how = ("rectified: intrinsics from P (give rectified=0 if it is the raw image)" if self.rectified else
                   "raw: intrinsics from K" + (", undistorted with D" if info["D"].any() else "") +
                   " (give rectified=1 if it is already rectified)")
            log.warning("%s: P[:3,:3] (%s) differs from K (%s); %s is read as %s", where, _fxy(P), _fxy(K),
                        self.topics["image"], how)

    def _intrinsics(self, t: float, h: int, w: int) -> tuple[np.ndarray, dict[str, Any], dict | None]:
        """K, meta, and the CameraInfo to undistort with (None: the image is used as it is)."""
        if self.K_query is not None:
            return self.K_query.copy(), {}, None
        info = self._infos[int(np.argmin(np.abs(self._info_stamps - t)))][1]
        if (info["height"], info["width"]) != (h, w) and info["height"] and info["width"]:
            raise SourceError(f"{self.uri.raw}: CameraInfo {self.topics['info']} is for {info['width']}×"
                              f"{info['height']} images, {self.topics['image']} is {w}×{h}")
        key = _calibration_key(info)
        if key not in self._calib:
            self._check_calibration(info, warn=False)
            where = f"{self.uri.raw}: CameraInfo {self.topics['info']}"
            K = check_K(info["P"][:, :3] if self.rectified else info["K"],
                        f"{where} {'P[:3,:3]' if self.rectified else 'K'}")
            undistort = not self.rectified and bool(info["D"].any())
            self._calib[key] = (K, {"distortion": info["D"], "distortion_model": info["model"],
                                  "rectified": self.rectified, "intrinsics": "P" if self.rectified else "K",
                                  "undistorted": undistort})
        K, meta = self._calib[key]
        return K.copy(), dict(meta), info if meta["undistorted"] else None

    def _undistort(self, img: np.ndarray, info: dict[str, Any], interp: int) -> np.ndarray:
        """A raw image (colour, or dense depth with INTER_NEAREST) undistorted with the CameraInfo's K and D."""
        h, w = img.shape[:2]
        key = (*_calibration_key(info), h, w)
        if key not in self._maps:
            K, D = info["K"], info["D"]
            if info["model"] == "equidistant":
                maps = cv2.fisheye.initUndistortRectifyMap(K, D[:4], np.eye(3), K, (w, h), cv2.CV_32FC1)
            else:
                maps = cv2.initUndistortRectifyMap(K, D, None, K, (w, h), cv2.CV_32FC1)
            self._maps[key] = maps
        mx, my = self._maps[key]
        return cv2.remap(img, mx, my, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def _undistort_sparse(self, sparse: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """A raw sparse depth image undistorted point by point (a remap would drop or copy points)."""
        v, u = np.nonzero(sparse)
        if not v.size:
            return sparse
        pts = np.stack([u, v], axis=1).astype(np.float64).reshape(-1, 1, 2)
        K, D = info["K"], info["D"]
        if info["model"] == "equidistant":
            xy = cv2.fisheye.undistortPoints(pts, K, D[:4]).reshape(-1, 2)
        else:
            xy = cv2.undistortPoints(pts, K, D).reshape(-1, 2)
        z = sparse[v, u].astype(np.float64)
        return project_points(np.stack([xy[:, 0] * z, xy[:, 1] * z, z], axis=1), K, *sparse.shape)

    def _read(self, i: int) -> Frame:
        rec = self.records[i]
        mt, msg, t = self._message("image", rec["image"])
        rgb = rm.colour(mt, msg, self.topics["image"])
        h, w = rgb.shape[:2]
        K, meta, raw = self._intrinsics(t, h, w)
        if raw is not None:
            rgb = self._undistort(rgb, raw, cv2.INTER_LINEAR)
        meta.update(image_stamp=t, frame_id=msg.header.frame_id)
        dense: dict[str, np.ndarray] = {}
        for key in ("depth", "sparse_image"):
            if key in rec:
                dmt, dmsg, ds = self._message(key, rec[key])
                dense[key] = rm.depth(dmt, dmsg, self.topics[key])
                if dense[key].shape != (h, w):
                    raise SourceError(f"{self.uri.raw}: {self.topics[key]} is {dense[key].shape[1]}×"
                                      f"{dense[key].shape[0]} but {self.topics['image']} is {w}×{h}: the depth must "
                                      "be registered to the colour image (e.g. aligned_depth_to_color)")
                if raw is not None:
                    dense[key] = (self._undistort(dense[key], raw, cv2.INTER_NEAREST) if key == "depth"
                                  else self._undistort_sparse(dense[key], raw))
                meta.update({f"{key}_stamp": ds, f"{key}_dt": ds - t})
        sparse = dense.get("sparse_image")
        for key in ("cloud", "scan"):
            if key in rec:
                cmt, cmsg, cs = self._message(key, rec[key])
                if key == "cloud":
                    sparse = project_points(transform_points(self.T, rm.cloud_points(cmsg, self.topics[key])),
                                            K, h, w)
                else:
                    sparse = project_scan(*rm.scan_arrays(cmsg), self.T, K, h, w)
                meta.update({f"{key}_stamp": cs, f"{key}_dt": cs - t})
        if sparse is None:
            sparse = np.zeros((h, w), np.float32)
        return Frame(rgb, sparse, dense.get("depth"), K, t, self.uri.raw, i, meta)

    def info(self) -> dict[str, Any]:
        return {**super().info(), "frames_in_bag": self.frames_in_bag, "unmatched": dict(self.unmatched),
                "tolerance_s": self.tolerance, "topics": dict(self.topics)}

    def close(self) -> None:
        super().close()
        self._close_readers()

    def _close_readers(self) -> None:
        with self._lock:
            readers, self._readers = list(self._readers.values()), {}
        for r in readers:
            with suppress(Exception):  # a reader of another thread's sqlite connection cannot close from here
                r.close()


def open_source(uri: SourceURI) -> RosbagSource:
    return RosbagSource(uri)
