"""OAK (depthai 3.x): message → Frame conversion from real dai.ImgFrame / CalibrationHandler objects, and a
clear, fast failure when no device is attached."""
import time
from datetime import timedelta

import numpy as np
import pytest

dai = pytest.importorskip("depthai")

from proxytta_edge.adapters.oak import frame_from_group, frame_from_messages  # noqa: E402
from proxytta_edge.adapters.source import SourceError, open_source  # noqa: E402
from proxytta_edge.adapters.sparse import make_sampler  # noqa: E402

H, W = 36, 64  # 16:9, like the 1920×1080 the calibration below is stored at


def calibration(tmp_path=None):
    calib = dai.CalibrationHandler()
    calib.setCameraIntrinsics(dai.CameraBoardSocket.CAM_A, [[1500.0, 0, 960], [0, 1490.0, 540], [0, 0, 1]],
                              1920, 1080)
    if tmp_path is None:
        return calib
    path = tmp_path / "calib.json"  # the EEPROM JSON a device dump or calibration run writes
    assert calib.eepromToJsonFile(path)
    return dai.CalibrationHandler(path)


def bgr_image() -> np.ndarray:
    y, x = np.mgrid[0:H, 0:W]
    return np.stack([x * 3, y * 5, 128 + 0 * x], axis=2).astype(np.uint8)  # smooth: survives NV12 subsampling


def img_msg(img: np.ndarray, kind, t: float, seq: int = 0):
    msg = dai.ImgFrame()
    msg.setCvFrame(img, kind)
    msg.setTimestamp(timedelta(seconds=t))
    msg.setSequenceNum(seq)
    return msg


def depth_msg(mm: np.ndarray, t: float):
    msg = dai.ImgFrame()
    msg.setWidth(mm.shape[1])
    msg.setHeight(mm.shape[0])
    msg.setType(dai.ImgFrame.Type.RAW16)
    msg.setData(mm.astype(np.uint16).view(np.uint8).reshape(-1))
    msg.setTimestamp(timedelta(seconds=t))
    return msg


def depth_mm(h: int = H, w: int = W) -> np.ndarray:
    mm = (500 + 10 * np.arange(h * w) % 4000).reshape(h, w).astype(np.uint16)
    mm[0, :5] = 0  # invalid stereo pixels stay 0
    return mm


def test_bgr_message_and_depth_in_mm(tmp_path):
    bgr = bgr_image()
    frame = frame_from_messages(img_msg(bgr, dai.ImgFrame.Type.BGR888i, 12.5, seq=7),
                                depth_msg(depth_mm(), 12.52), calibration(tmp_path), index=3)
    np.testing.assert_array_equal(frame.rgb, bgr[:, :, ::-1])
    assert frame.gt is None and not frame.sparse.any()  # no sampler: zeros
    stereo = frame.meta["stereo_depth"]
    assert stereo.dtype == np.float32
    np.testing.assert_allclose(stereo, depth_mm() / 1000.0, rtol=1e-6)
    assert stereo[0, 0] == 0 and stereo[1, 0] == pytest.approx((500 + 10 * W % 4000) / 1000)
    # K for 64×36 from a 1920×1080 calibration: everything scales by 1/30
    np.testing.assert_allclose(frame.K, [[50, 0, 32], [0, 1490 / 30, 18], [0, 0, 1]], rtol=1e-6)
    assert frame.t == pytest.approx(12.5) and frame.meta["depth_dt"] == pytest.approx(0.02)
    assert frame.meta["sequence"] == 7 and frame.index == 3


def test_nv12_message_is_converted_to_rgb():
    bgr = bgr_image()
    frame = frame_from_messages(img_msg(bgr, dai.ImgFrame.Type.NV12, 1.0), depth_msg(depth_mm(), 1.0),
                                calibration())
    assert frame.rgb.shape == (H, W, 3)
    err = np.abs(frame.rgb.astype(int) - bgr[:, :, ::-1].astype(int))
    assert err.mean() < 4 and np.median(err) <= 3  # YUV 4:2:0 round trip


def test_sparse_is_sampled_from_stereo_and_depth_follows_rgb_size():
    rng = np.random.default_rng(0)
    half = depth_mm(H // 2, W // 2)
    frame = frame_from_messages(img_msg(bgr_image(), dai.ImgFrame.Type.BGR888i, 2.0), depth_msg(half, 2.0),
                                calibration(), sampler=make_sampler("uniform:0.5"), rng=rng)
    stereo = frame.meta["stereo_depth"]
    assert stereo.shape == (H, W)
    np.testing.assert_allclose(stereo[::2, ::2], half / 1000.0, rtol=1e-6)  # nearest, never interpolated
    hit = frame.sparse > 0
    assert 0.3 < hit.mean() < 0.7
    np.testing.assert_array_equal(frame.sparse[hit], stereo[hit])


def test_group_from_a_host_sync_node():
    """A real Sync node (run on the host) pairs the two messages; its MessageGroup converts like the device's."""
    pipeline = dai.Pipeline(False)
    sync = pipeline.create(dai.node.Sync)
    sync.setRunOnHost(True)
    sync.setSyncThreshold(timedelta(milliseconds=20))
    q_rgb, q_depth = sync.inputs["rgb"].createInputQueue(), sync.inputs["depth"].createInputQueue()
    out = sync.out.createOutputQueue(maxSize=4, blocking=False)
    pipeline.start()
    try:
        now = dai.Clock.now()
        rgb = img_msg(bgr_image(), dai.ImgFrame.Type.BGR888i, 0.0)
        rgb.setTimestamp(now)
        depth = depth_msg(depth_mm(), 0.0)
        depth.setTimestamp(now + timedelta(milliseconds=5))
        q_rgb.send(rgb)
        q_depth.send(depth)
        group = out.get(timedelta(seconds=5))
    finally:
        pipeline.stop()
    assert group is not None
    frame = frame_from_group(group, calibration())
    np.testing.assert_array_equal(frame.rgb, bgr_image()[:, :, ::-1])
    np.testing.assert_allclose(frame.meta["stereo_depth"], depth_mm() / 1000.0, rtol=1e-6)
    # depthai's clock is the host's monotonic clock, the one serial scans are stamped with
    assert abs(frame.meta["host_t"] - time.monotonic()) < 5.0


def test_calibration_without_rgb_intrinsics_is_a_clear_error():
    with pytest.raises(SourceError, match="no intrinsics for"):
        frame_from_messages(img_msg(bgr_image(), dai.ImgFrame.Type.BGR888i, 0.0), depth_msg(depth_mm(), 0.0),
                            dai.CalibrationHandler())


def test_no_device_fails_fast_with_one_line():
    t0 = time.monotonic()
    with pytest.raises(SourceError) as err:
        open_source("oak://NO-SUCH-OAK-0000?timeout=0.5")
    assert time.monotonic() - t0 < 3.0
    assert "no OAK device" in str(err.value) and "\n" not in str(err.value)
    if not dai.Device.getAllAvailableDevices():
        with pytest.raises(SourceError, match=r"no OAK device found within 0.5 s"):
            open_source("oak://?timeout=0.5")


def test_bad_query_fails_before_the_device_search():
    with pytest.raises(SourceError, match="sparse=bogus"):
        open_source("oak://?sparse=bogus:1&timeout=30")
    with pytest.raises(SourceError, match="fps must be"):
        open_source("oak://?fps=0")
    with pytest.raises(SourceError, match=r"unknown query parameter\(s\) fsp \(known for oak: .*fps"):
        open_source("oak://?fsp=15&timeout=30")  # refused at once, not after a 30 s device search
