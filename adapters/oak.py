"""Luxonis OAK cameras through depthai 3.x: `oak://[device-id]?size=240x320&sparse=harris:1500&fps=15`.

Pipeline (v3 API): a Camera node on CAM_A gives RGB at the requested size (NV12); Camera nodes on CAM_B/CAM_C
feed StereoDepth, whose depth is aligned to CAM_A and output at the same size (on RVC4 an ImageAlign node does
the alignment); a Sync node pairs the two; the host reads one output queue with a timeout. Depth (uint16 mm)
becomes metres; K is `readCalibration().getCameraIntrinsics(CAM_A, w, h)`; the sparse input is sampled from
the stereo depth by `adapters.sparse.make_sampler(sparse)`, the dense stereo depth goes into
`meta["stereo_depth"]`, and gt is None (stereo is not ground truth).

Other query keys: `timeout=S` (default 5) bounds the device search and every wait for a frame pair; `seed=N`
seeds the sampler. `frame_from_messages` / `frame_from_group` are the pure message → Frame conversion (tested
without hardware). Time stamps are depthai's host-synced clock, which on Linux is `time.monotonic()`: the
clock serial scans are stamped with, so an OAK can be paired with a range sensor too.
"""
from __future__ import annotations

import logging
import threading
import time
from datetime import timedelta
from typing import Any, Callable, Iterator

import numpy as np

from .frame import Frame
from .live import Backoff
from .source import FrameSource, SourceError, SourceURI

log = logging.getLogger(__name__)

DEFAULT_SIZE = (240, 320)
MONO_SIZE = (640, 400)  # (w, h) fed to StereoDepth: the OV9282 400p mode every OAK-D supports


def _rgb_array(msg: Any) -> np.ndarray:
    """RGB uint8 H×W×3 from an ImgFrame of any colour or grey type (depthai converts to BGR / grey)."""
    import cv2

    img = msg.getCvFrame()
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _depth_metres(msg: Any, height: int, width: int) -> np.ndarray:
    import cv2

    mm = msg.getFrame()
    if mm.ndim != 2:
        raise SourceError(f"oak: depth message of type {msg.getType()} is not a single-channel depth map")
    depth = mm.astype(np.float32) * np.float32(0.001)
    if depth.shape != (height, width):  # aligned but at another size: move samples, never interpolate
        depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)
    return depth


def frame_from_messages(rgb_msg: Any, depth_msg: Any, calib: Any, *,
                        sampler: Callable[[np.ndarray, np.ndarray, np.random.Generator], np.ndarray] | None = None,
                        rng: np.random.Generator | None = None, index: int = 0, source: str = "oak://",
                        socket: Any = None) -> Frame:
    """A Frame from a synced RGB ImgFrame, a depth ImgFrame aligned to it (uint16 mm) and the device calibration.

    K is the calibration's CAM_A intrinsics for the RGB message's own size. Without a sampler the sparse map
    is zeros (e.g. when a range sensor is paired in later)."""
    import depthai as dai

    rgb = _rgb_array(rgb_msg)
    h, w = rgb.shape[:2]
    depth = _depth_metres(depth_msg, h, w)
    socket = dai.CameraBoardSocket.CAM_A if socket is None else socket
    try:
        K = np.asarray(calib.getCameraIntrinsics(socket, w, h), np.float64)
    except RuntimeError as exc:
        raise SourceError(f"{source}: the device calibration has no intrinsics for {socket} ({exc})") from None
    t = rgb_msg.getTimestamp().total_seconds()
    meta: dict[str, Any] = {"stereo_depth": depth, "host_t": t, "sequence": rgb_msg.getSequenceNum(),
                            "depth_dt": depth_msg.getTimestamp().total_seconds() - t}
    tr = rgb_msg.getTransformation()
    if tr.isValid():  # the device's own account of crops/scales, kept to cross-check K
        meta["K_from_frame"] = np.asarray(tr.getIntrinsicMatrix(), np.float64)
    if sampler is not None:
        sparse = sampler(depth, rgb, rng if rng is not None else np.random.default_rng(index))
    else:
        sparse = np.zeros((h, w), np.float32)
    return Frame(rgb, sparse, None, K, t, source, index, meta)


def frame_from_group(group: Any, calib: Any, **kwargs: Any) -> Frame:
    """`frame_from_messages` for a Sync node's MessageGroup with members "rgb" and "depth"."""
    names = set(group.getMessageNames())
    if not {"rgb", "depth"} <= names:
        raise SourceError(f"oak: synced group has {sorted(names)}, expected 'rgb' and 'depth'")
    return frame_from_messages(group["rgb"], group["depth"], calib, **kwargs)


def find_device(device_id: str, timeout: float, raw: str, stop: threading.Event | None = None) -> Any:
    """The DeviceInfo of an attached OAK (any, or the one named by id / name / IP), polling up to `timeout`
    (None at once when `stop` is set)."""
    import depthai as dai

    deadline = time.monotonic() + timeout
    seen: list[str] = []
    while True:
        infos = dai.Device.getAllAvailableDevices()
        seen = [i.getDeviceId() for i in infos]
        for info in infos:
            if not device_id or device_id in (info.getDeviceId(), info.name):
                return info
        if time.monotonic() >= deadline:
            break
        if stop is not None and stop.wait(0.2):
            return None
        if stop is None:
            time.sleep(0.2)
    if device_id and seen:
        raise SourceError(f"{raw}: no OAK device '{device_id}' within {timeout:g} s (found: {', '.join(seen)})")
    raise SourceError(f"{raw}: no OAK device found within {timeout:g} s: check the USB cable (USB3 port), that "
                      "deploy/99-proxytta.rules is installed (then replug), and in a container pass /dev/bus/usb")


def build_pipeline(device: Any, size: tuple[int, int], fps: float) -> tuple[Any, Any]:
    """(pipeline, queue of synced {"rgb", "depth"} MessageGroups) on an opened device."""
    import depthai as dai

    h, w = size
    pipeline = dai.Pipeline(device)
    cam = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A, sensorFps=fps)
    left = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B, sensorFps=fps)
    right = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C, sensorFps=fps)
    stereo = pipeline.create(dai.node.StereoDepth)
    stereo.setDefaultProfilePreset(dai.node.StereoDepth.PresetMode.DEFAULT)
    stereo.setLeftRightCheck(True)
    left.requestOutput(MONO_SIZE, fps=fps).link(stereo.left)
    right.requestOutput(MONO_SIZE, fps=fps).link(stereo.right)
    rgb_out = cam.requestOutput((w, h), dai.ImgFrame.Type.NV12, fps=fps)
    sync = pipeline.create(dai.node.Sync)
    sync.setSyncThreshold(timedelta(seconds=0.5 / fps))
    rgb_out.link(sync.inputs["rgb"])
    if device.getPlatform() == dai.Platform.RVC4:  # no on-chip depth alignment there: an ImageAlign node
        align = pipeline.create(dai.node.ImageAlign)
        stereo.depth.link(align.input)
        rgb_out.link(align.inputAlignTo)
        align.outputAligned.link(sync.inputs["depth"])
    else:
        stereo.setDepthAlign(dai.CameraBoardSocket.CAM_A)
        stereo.setOutputSize(w, h)
        stereo.depth.link(sync.inputs["depth"])
    queue = sync.out.createOutputQueue(maxSize=4, blocking=False)  # old pairs are dropped, never queued up
    return pipeline, queue


class OakSource(FrameSource):
    live = True
    query_keys = ("size", "fps", "timeout", "seed", "sparse")
    POLL_S = 0.2  # the output queue is read in slices this long, so a stop is seen promptly

    def __init__(self, uri: SourceURI):
        super().__init__(uri)
        self.size = uri.size() or DEFAULT_SIZE
        self.fps = uri.float("fps", 15.0)
        if not 0 < self.fps <= 120:
            raise SourceError(f"{uri.raw}: fps must be in (0, 120], got {self.fps:g}")
        self.timeout = uri.float("timeout", 5.0)
        self.seed = uri.int("seed", 0)
        spec = uri.query.get("sparse", "harris:1500")
        from .sparse import make_sampler

        try:
            self._sampler = make_sampler(spec)
        except ValueError as exc:
            raise SourceError(f"{uri.raw}: sparse={spec}: {exc}") from None
        import depthai as dai

        self._dai = dai
        self.device_id = uri.path
        self._info = find_device(self.device_id, self.timeout, uri.raw)
        self._device = self._pipeline = self._queue = self._calib = None
        self._index = 0
        self._backoff = Backoff(0.5, 2.0, 10.0)
        self._connect()

    def _connect(self) -> None:
        dai = self._dai
        try:
            self._device = dai.Device(self._info)
            self._calib = self._device.readCalibration()
            self._pipeline, self._queue = build_pipeline(self._device, self.size, self.fps)
            self._pipeline.start()
        except RuntimeError as exc:
            self._disconnect()
            raise SourceError(f"{self.uri.raw}: cannot start the OAK pipeline on {self._info.getDeviceId()}: "
                              f"{exc}") from None

    def _disconnect(self) -> None:
        for obj, name in ((self._pipeline, "stop"), (self._device, "close")):
            if obj is not None:
                try:
                    getattr(obj, name)()
                except RuntimeError as exc:
                    log.debug("oak: %s failed: %s", name, exc)
        self._device = self._pipeline = self._queue = None

    def _reconnect(self, why: str) -> None:
        """Lost device: back off and rebuild until it answers again (the runtime keeps its state meanwhile)."""
        self._disconnect()
        while not self.stopping:
            delay = self._backoff.next()
            log.warning("%s: %s; reconnecting in %.1f s", self.uri.raw, why, delay)
            if self._stop_event.wait(delay):
                return
            try:
                info = find_device(self.device_id, self.timeout, self.uri.raw, self._stop_event)
                if info is None:
                    return
                self._info = info
                self._connect()
                self._backoff.reset()
                return
            except SourceError as exc:
                why = str(exc)

    def _next_group(self) -> Any:
        """The next synced group, waiting up to `timeout` in short slices; None on timeout or stop."""
        deadline = time.monotonic() + self.timeout
        wait = timedelta(seconds=self.POLL_S)
        while not self.stopping:
            group = self._queue.get(wait)
            if group is not None or time.monotonic() >= deadline:
                return group
        return None

    def __iter__(self) -> Iterator[Frame]:
        delivered = False
        while not self.stopping:
            try:
                group = self._next_group()
            except RuntimeError as exc:  # XLink error / device gone
                self._reconnect(f"device lost ({exc})")
                continue
            if self.stopping:
                return
            if group is None:
                if not delivered:
                    raise SourceError(f"{self.uri.raw}: the OAK delivered no RGB+depth pair in {self.timeout:g} s "
                                      "(USB2 port or cable? try a lower fps)")
                self._reconnect(f"no frame for {self.timeout:g} s")
                continue
            rng = np.random.default_rng([self.seed, self._index])
            frame = frame_from_group(group, self._calib, sampler=self._sampler, rng=rng, index=self._index,
                                     source=self.uri.raw)
            self._index += 1
            delivered = True
            yield frame

    def close(self) -> None:
        self.stop()
        self._disconnect()


def open_source(uri: SourceURI) -> OakSource:
    return OakSource(uri)
