"""OpenCV cameras: `cam:0` (a device index, or `cam:/dev/video2`) and `cam:FILE.mp4` (a recorded video).

Query: intrinsics from `calib=FILE` (OpenCV FileStorage YAML/JSON/XML, or ROS camera_info YAML, with
`camera_matrix` / `K` / `cameraMatrix`; optional `image_width`/`image_height` when calibrated at another
resolution) or `fx=&fy=&cx=&cy=` (fy defaults to fx, cx/cy to the image centre); failing both, K is assumed
from a 60° horizontal field of view and `meta["warnings"]` says so. `size=HxW` centre-crops and resizes (K
follows); `frames=START:STOP[:STEP]` selects video frames, `frames=N` stops a live camera after N frames;
`timeout=S` (default 5) bounds the wait for a live camera's first frame; `capture=HxW` and `fps=` ask a live
camera for a mode.

Frames are RGB (converted from OpenCV's BGR) with an all-zero sparse map (the depth comes from a paired range
sensor, see adapters.paired) and gt None. `t` is frame index / fps for a video and host `time.monotonic()` at
capture for a live camera; `meta["host_t"]` is always the host time the frame was read (pairing uses it).
A frame that fails to decode is skipped and counted (`bad_frames`); a live camera that is lost is reopened
with capped backoff while the iterator waits for it.
"""
from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .frame import Frame, center_crop_to_aspect, resize_frame, scale_intrinsics
from .live import Backoff, LatestSlot, ReaderThread
from .source import BASE_QUERY_KEYS, FrameSource, RecordedSource, SourceError, SourceURI

log = logging.getLogger(__name__)

DEFAULT_HFOV_DEG = 60.0
_MATRIX_KEYS = ("camera_matrix", "K", "cameraMatrix", "intrinsics")
INTRINSICS_KEYS = ("calib", "fx", "fy", "cx", "cy")


def _node_value(node: Any) -> Any:
    """A cv2.FileNode as nested Python lists / floats (opencv-matrix and ROS {rows, cols, data} alike)."""
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    if node.isMap():
        if not node.getNode("dt").empty():
            return node.mat().tolist()
        data = node.getNode("data")
        return None if data.empty() else _node_value(data)
    if node.isInt() or node.isReal():
        return node.real()
    return None


def load_camera_matrix(path: str | Path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """(K, (width, height) it was calibrated at, or None) from an OpenCV FileStorage / ROS calibration file."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise SourceError(f"{path}: calibration file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        ok = fs.isOpened()
    except (cv2.error, SystemError) as exc:
        raise SourceError(f"{path}: not a readable YAML/JSON/XML calibration file ({str(exc).strip()[:120]})") from None
    if not ok:
        raise SourceError(f"{path}: not a readable YAML/JSON/XML calibration file")
    try:
        key = next((k for k in _MATRIX_KEYS if not fs.getNode(k).empty()), None)
        if key is None:
            raise SourceError(f"{path}: no camera matrix: expected a field named one of {', '.join(_MATRIX_KEYS)}")
        try:
            K = np.asarray(_node_value(fs.getNode(key)), dtype=np.float64).reshape(3, 3)
        except (TypeError, ValueError):
            raise SourceError(f"{path}: field '{key}' must hold 9 numbers (a 3×3 camera matrix)") from None
        if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
            raise SourceError(f"{path}: field '{key}' is not a camera matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]: "
                              f"{K.tolist()}")
        w, h = fs.getNode("image_width"), fs.getNode("image_height")
        size = (int(w.real()), int(h.real())) if not (w.empty() or h.empty()) else None
    finally:
        fs.release()
    return K, size


def default_K(width: int, height: int, hfov_deg: float = DEFAULT_HFOV_DEG) -> np.ndarray:
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[f, 0, (width - 1) / 2.0], [0, f, (height - 1) / 2.0], [0, 0, 1]], np.float64)


def resolve_intrinsics(uri: SourceURI, width: int, height: int) -> tuple[np.ndarray, str, str | None]:
    """(K for a width×height image, where it came from, a warning or None) per the URI's query."""
    if "calib" in uri.query:
        K, size = load_camera_matrix(uri.query["calib"])
        if size is not None and size != (width, height):
            K = scale_intrinsics(K, width / size[0], height / size[1])
        return K, f"calib:{uri.query['calib']}", None
    if "fx" in uri.query:
        fx = uri.float("fx")
        fy = uri.float("fy", fx)
        if not (fx > 0 and fy > 0):
            raise SourceError(f"{uri.raw}: fx and fy must be positive, got fx={fx}, fy={fy}")
        K = np.array([[fx, 0, uri.float("cx", (width - 1) / 2.0)],
                      [0, fy, uri.float("cy", (height - 1) / 2.0)], [0, 0, 1]], np.float64)
        return K, "query", None
    if any(k in uri.query for k in ("fy", "cx", "cy")):
        raise SourceError(f"{uri.raw}: intrinsics from the query need fx (and optionally fy, cx, cy)")
    return (default_K(width, height), f"default:{DEFAULT_HFOV_DEG:g}deg-hfov",
            f"K assumed from a {DEFAULT_HFOV_DEG:g}° horizontal field of view; pass calib=FILE or fx=&fy=&cx=&cy=")


class _Intrinsics:
    """K per image size, resolved once (a calibration file is read once, not per frame)."""

    def __init__(self, uri: SourceURI):
        self.uri = uri
        self._cache: dict[tuple[int, int], tuple[np.ndarray, str, str | None]] = {}

    def __call__(self, width: int, height: int) -> tuple[np.ndarray, str, str | None]:
        if (width, height) not in self._cache:
            K, origin, warning = resolve_intrinsics(self.uri, width, height)
            if warning:
                log.warning("%s: %s", self.uri.raw, warning)
            self._cache[(width, height)] = (K, origin, warning)
        return self._cache[(width, height)]


def _frame_from_bgr(bgr: np.ndarray, intrinsics: _Intrinsics, t: float, host_t: float, source: str,
                    index: int) -> Frame:
    import cv2

    if bgr.ndim == 2:
        rgb = cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
    else:
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGRA2RGB if bgr.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    h, w = rgb.shape[:2]
    K, origin, warning = intrinsics(w, h)
    meta: dict[str, Any] = {"host_t": host_t, "K_source": origin}
    if warning:
        meta["warnings"] = [warning]
    return Frame(np.ascontiguousarray(rgb), np.zeros((h, w), np.float32), None, K.copy(), t, source, index, meta)


class VideoFileSource(RecordedSource):
    """A recorded video read as a stream: sequential iteration skips (and counts) undecodable frames."""

    native_sparse = True  # camera frames carry no depth: their sparse map is zeros until paired
    query_keys = BASE_QUERY_KEYS + INTRINSICS_KEYS + ("timeout",)  # timeout: shared with a paired sensor
    MAX_BAD_RUN = 10

    def __init__(self, uri: SourceURI):
        import cv2

        super().__init__(uri)
        self.path = Path(uri.path)
        if not self.path.is_file():
            raise SourceError(f"{uri.raw}: video file '{self.path}' not found")
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise SourceError(f"{uri.raw}: OpenCV cannot open '{self.path}' (unknown container or codec)")
        self._n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = cap.get(cv2.CAP_PROP_FPS)
        cap.release()
        self.fps = fps if fps and fps > 0 else 30.0
        if not (fps and fps > 0):
            log.warning("%s: the video has no frame rate; time stamps assume 30 fps", uri.raw)
        self._intrinsics = _Intrinsics(uri)
        self.bad_frames = 0

    def _count(self) -> int:
        return max(self._n, 0)

    def _frame(self, bgr: np.ndarray, i: int) -> Frame:
        return _frame_from_bgr(bgr, self._intrinsics, i / self.fps, time.monotonic(), self.uri.raw, i)

    def _read(self, i: int) -> Frame:
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        try:
            cap.set(cv2.CAP_PROP_POS_FRAMES, i)
            ok, bgr = cap.read()
        finally:
            cap.release()
        if not ok or bgr is None:
            raise SourceError(f"{self.uri.raw}: frame {i} could not be decoded")
        return self._frame(bgr, i)

    def __iter__(self) -> Iterator[Frame]:
        import cv2

        wanted = self.indices
        cap = cv2.VideoCapture(str(self.path))
        run = 0  # failures in a row: past MAX_BAD_RUN the container overstated its frame count
        try:
            pos = 0
            if wanted.start > 0:
                cap.set(cv2.CAP_PROP_POS_FRAMES, wanted.start)
                pos = wanted.start
            for i in wanted:
                if self.stopping:
                    return
                while pos < i:  # frames between steps are grabbed, not decoded
                    cap.grab()
                    pos += 1
                ok, bgr = cap.read()
                pos += 1
                if not ok or bgr is None:
                    self.bad_frames += 1
                    run += 1
                    if run >= self.MAX_BAD_RUN:
                        log.warning("%s: %d frames in a row could not be decoded; stopping at frame %d",
                                    self.uri.raw, run, i)
                        return
                    log.warning("%s: frame %d could not be decoded; skipped", self.uri.raw, i)
                    continue
                run = 0
                yield self.postprocess(self._frame(bgr, i))
        finally:
            cap.release()


def _hxw(uri: SourceURI, key: str) -> tuple[int, int] | None:
    if key not in uri.query:
        return None
    try:
        h, w = (int(x) for x in uri.query[key].lower().split("x"))
    except ValueError:
        raise SourceError(f"{uri.raw}: {key} must be HxW (e.g. 480x640), got '{uri.query[key]}'") from None
    return h, w


class LiveCameraSource(FrameSource):
    """A live OpenCV camera read by a background thread; iteration always yields the newest frame."""

    live = True
    query_keys = INTRINSICS_KEYS + ("size", "frames", "timeout", "capture", "fps")
    MAX_BAD_READS = 10  # failed reads in a row that count as a lost device

    def __init__(self, uri: SourceURI):
        super().__init__(uri)
        self.device: int | str = int(uri.path) if uri.path.isdigit() else uri.path
        self.timeout = uri.float("timeout", 5.0)
        self._size = uri.size()
        self._capture = _hxw(uri, "capture")
        self._fps = uri.float("fps")
        spec = uri.query.get("frames")
        self._limit = int(spec) if spec is not None and spec.isdigit() else None
        self._intrinsics = _Intrinsics(uri)
        self.bad_frames = 0
        self._bad_run = 0
        self._index = 0
        self._slot: LatestSlot[tuple[float, np.ndarray]] = LatestSlot()
        self._reader = ReaderThread(f"camera {self.device}", self._open, self._step, lambda cap: cap.release(),
                                    log, Backoff(0.2, 2.0, 5.0))
        self._reader.start()

    def _open(self) -> Any:
        import cv2

        cap = cv2.VideoCapture(self.device)
        if not cap.isOpened():
            cap.release()
            raise OSError(f"cannot open camera {self.device}")
        if self._capture is not None:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self._capture[0])
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self._capture[1])
        if self._fps:
            cap.set(cv2.CAP_PROP_FPS, self._fps)
        self._bad_run = 0
        return cap

    def _step(self, cap: Any) -> None:
        ok, bgr = cap.read()
        if not ok or bgr is None:
            self.bad_frames += 1
            self._bad_run += 1
            if self._bad_run >= self.MAX_BAD_READS:
                raise OSError(f"{self._bad_run} failed reads in a row (unplugged?)")
            time.sleep(0.01)
            return
        self._bad_run = 0
        self._slot.put((time.monotonic(), bgr))

    def _silence_message(self) -> str:
        err = f" (last error: {self._reader.last_error})" if self._reader.last_error else ""
        return (f"{self.uri.raw}: camera {self.device} delivered no frame in {self.timeout:g} s: check that it is "
                f"connected (ls /dev/video*), not in use by another program, and readable by this user "
                f"(group 'video'){err}")

    def __iter__(self) -> Iterator[Frame]:
        got = self._slot.get_newer(0, self.timeout, self._stop_event)
        if got is None and self.stopping:
            return
        if got is None:
            self._reader.stop()
            raise SourceError(self._silence_message())
        count = 0
        while True:
            seq, (host_t, bgr) = got
            frame = _frame_from_bgr(bgr, self._intrinsics, host_t, host_t, self.uri.raw, self._index)
            self._index += 1
            if self._size is not None:
                frame = resize_frame(center_crop_to_aspect(frame, *self._size), *self._size)
            yield frame
            count += 1
            if self._limit is not None and count >= self._limit:
                return
            got = self._slot.get_newer(seq, self.timeout, self._stop_event)
            while got is None:  # the reader thread is reconnecting; keep waiting, but say so (until stopped)
                if self.stopping:
                    return
                log.warning("%s: no frame for %g s (%s); still waiting", self.uri.raw, self.timeout,
                            self._reader.last_error or "no error reported")
                got = self._slot.get_newer(seq, self.timeout, self._stop_event)

    @property
    def reconnects(self) -> int:
        """Failed opens plus lost connections of the reader thread so far."""
        return self._reader.failures

    def close(self) -> None:
        self.stop()
        self._reader.stop()


def open_source(uri: SourceURI) -> FrameSource:
    if not uri.path:
        raise SourceError(f"'{uri.raw}': expected cam:INDEX (e.g. cam:0), cam:/dev/videoN or cam:FILE.mp4")
    if uri.path.isdigit() or uri.path.startswith("/dev/"):
        return LiveCameraSource(uri)
    return VideoFileSource(uri)
