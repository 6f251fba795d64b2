"""OpenCV cameras (`cam:FILE`, `cam:N`) and a camera paired with a serial lidar (`cam:...+serial:...`)."""
import json
import math
import time

import cv2
import numpy as np
import pytest

from proxytta_edge.adapters.camera import default_K, load_camera_matrix
from proxytta_edge.adapters.frame import scale_intrinsics
from proxytta_edge.adapters.serial_sensors import encode_ld06
from proxytta_edge.adapters.source import SourceError, open_source

H, W, FPS, N = 48, 64, 10.0, 6
COLOURS_BGR = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0), (0, 255, 255), (255, 0, 255)]


@pytest.fixture
def video(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    for bgr in COLOURS_BGR[:N]:
        writer.write(np.full((H, W, 3), bgr, np.uint8))
    writer.release()
    return path


def test_video_frames_size_intrinsics_and_time_stamps(video):
    src = open_source(f"cam:{video}?fx=60&fy=61&cx=31&cy=23")
    frames = list(src)
    assert len(src) == N and len(frames) == N
    for i, f in enumerate(frames):
        assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
        assert f.t == pytest.approx(i / FPS) and f.index == i
        assert not f.sparse.any() and f.gt is None
        b, g, r = COLOURS_BGR[i]
        np.testing.assert_allclose(f.rgb.reshape(-1, 3).mean(0), [r, g, b], atol=6)  # BGR → RGB
    np.testing.assert_array_equal(frames[0].K, [[60, 0, 31], [0, 61, 23], [0, 0, 1]])
    assert frames[0].meta["K_source"] == "query" and "warnings" not in frames[0].meta
    assert src[3].t == pytest.approx(0.3)  # random access too


def test_video_size_and_frame_range(video):
    frames = list(open_source(f"cam:{video}?fx=60&size=24x32&frames=1:6:2"))
    assert [f.index for f in frames] == [1, 3, 5]
    assert frames[0].rgb.shape == (24, 32, 3)
    np.testing.assert_allclose(frames[0].K, scale_intrinsics(
        np.array([[60, 0, (W - 1) / 2], [0, 60, (H - 1) / 2], [0, 0, 1]]), 0.5, 0.5))


def test_default_intrinsics_warn(video):
    f = next(iter(open_source(f"cam:{video}")))
    assert f.K[0, 0] == pytest.approx((W / 2) / math.tan(math.radians(30)))
    assert f.K[0, 0] == f.K[1, 1] and f.K[0, 2] == (W - 1) / 2
    assert "60° horizontal field of view" in f.meta["warnings"][0]
    np.testing.assert_array_equal(default_K(W, H), f.K)


def test_calibration_files(tmp_path, video):
    K2 = np.array([[120.0, 0, 63.5], [0, 118.0, 47.5], [0, 0, 1]])  # calibrated at 128×96, twice our size
    yml = tmp_path / "cam.yaml"
    fs = cv2.FileStorage(str(yml), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", K2)
    fs.write("image_width", 128)
    fs.write("image_height", 96)
    fs.release()
    ros = tmp_path / "ros.yaml"
    ros.write_text("image_width: 64\nimage_height: 48\ncamera_name: c\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                   "  data: [50.0, 0.0, 30.0, 0.0, 51.0, 22.0, 0.0, 0.0, 1.0]\n")
    js = tmp_path / "k.json"
    js.write_text(json.dumps({"K": [[40, 0, 30], [0, 41, 20], [0, 0, 1]]}))
    assert load_camera_matrix(yml)[1] == (128, 96)
    f = next(iter(open_source(f"cam:{video}?calib={yml}")))
    np.testing.assert_allclose(f.K, scale_intrinsics(K2, 0.5, 0.5))
    assert f.K[0, 0] == pytest.approx(60.0) and f.K[0, 2] == pytest.approx(31.5)
    np.testing.assert_array_equal(load_camera_matrix(ros)[0], [[50, 0, 30], [0, 51, 22], [0, 0, 1]])
    np.testing.assert_array_equal(load_camera_matrix(js)[0], [[40, 0, 30], [0, 41, 20], [0, 0, 1]])
    bad = tmp_path / "bad.yaml"
    bad.write_text("image_width: 64\n")
    with pytest.raises(SourceError, match="no camera matrix"):
        load_camera_matrix(bad)


def test_undecodable_frame_is_skipped_and_counted(video):
    data = bytearray(video.read_bytes())
    starts = [i for i in range(len(data) - 1) if data[i] == 0xFF and data[i + 1] == 0xD8]  # JPEG SOI markers
    assert len(starts) == N
    data[starts[2]:starts[3] - 8] = bytes(starts[3] - 8 - starts[2])  # wipe frame 2's JPEG
    video.write_bytes(bytes(data))
    src = open_source(f"cam:{video}?fx=60")
    frames = list(src)
    assert [f.index for f in frames] == [0, 1, 3, 4, 5] and src.bad_frames == 1
    assert frames[2].t == pytest.approx(0.3)


def test_missing_video_and_absent_camera_fail_clearly(tmp_path):
    with pytest.raises(SourceError, match="not found"):
        open_source(f"cam:{tmp_path / 'nope.mp4'}")
    src = open_source("cam:63?timeout=0.5")  # no such device index
    t0 = time.monotonic()
    with pytest.raises(SourceError, match=r"camera 63 delivered no frame in 0.5 s: check that it is connected"):
        next(iter(src))
    assert time.monotonic() - t0 < 2.0
    src.close()


# ------------------------------------------------------------------------------------------ pairing

T_BELOW = [[0, 1, 0, 0], [0, 0, 1, 0.10], [1, 0, 0, 0], [0, 0, 0, 1]]  # lidar 10 cm below, 0° ahead


def lidar_turn(points: dict[int, int]) -> bytes:
    """One turn of 30 packets (angles 0..359°, one per degree) plus the wrap; ranges in mm at chosen degrees."""
    out = b""
    for k in range(31):
        degs = [(k * 12 + j) % 360 for j in range(12)]
        out += encode_ld06(3600, degs[0], degs[-1], [points.get(d, 0) if k < 30 else 0 for d in degs],
                           [200] * 12, k)
    return out


def test_paired_stream_projects_scans_at_expected_pixels(tmp_path, video):
    ext = tmp_path / "T.json"
    ext.write_text(json.dumps({"T_cam_from_sensor": T_BELOW}))
    src = open_source(f"cam:{video}+serial:loop://?model=ld06&extrinsics={ext}&tolerance=5&fx=50&cx=32&cy=24")
    try:
        src.ranges.port.write(lidar_turn({0: 2500, 10: 2500, 180: 1000}))
        frames = list(src)
    finally:
        src.close()
    assert len(frames) == N and src.stats == {"frames": N, "paired": N, "unpaired": 0}
    # 0°: sensor (2.5, 0, 0) → camera (0, 0.1, 2.5) → u = 32, v = 24 + 50·0.1/2.5 = 26
    # 10°: camera (2.5 sin10°, 0.1, 2.5 cos10°) → u = 32 + 50 tan10° = 40.82 → 41, v = 24 + 5/2.462 = 26.03 → 26
    # 180°: behind the camera
    z10 = 2.5 * math.cos(math.radians(10))
    for f in frames:
        assert list(zip(*np.nonzero(f.sparse))) == [(26, 32), (26, 41)]
        np.testing.assert_allclose(f.sparse[26, [32, 41]], [2.5, z10], rtol=1e-6)
        assert f.meta["paired"] and f.meta["scan_points"] == 360 and f.meta["sparse_points"] == 2
        assert f.K[0, 0] == 50 and f.rgb.shape == (H, W, 3)


def test_paired_frames_without_a_scan_in_tolerance_get_zero_sparse(tmp_path, video):
    ext = tmp_path / "T.txt"
    ext.write_text("\n".join(" ".join(str(x) for x in row) for row in T_BELOW))
    src = open_source(f"cam:{video}?fx=50+serial:loop://?model=ld06&extrinsics={ext}&tolerance=0.01")
    try:
        src.ranges.port.write(lidar_turn({0: 2500}))
        src.ranges.wait_first(2.0)
        time.sleep(0.1)  # the only scan is now older than the 10 ms tolerance
        frames = list(src)
    finally:
        src.close()
    assert len(frames) == N and src.stats["unpaired"] == N
    assert all(not f.sparse.any() and f.meta["paired"] is False for f in frames)


def test_paired_uri_errors(tmp_path, video):
    with pytest.raises(SourceError, match="'extrinsics' is required"):
        open_source(f"cam:{video}+serial:loop://?model=ld06")
    ext = tmp_path / "T.json"
    ext.write_text(json.dumps({"T_cam_from_sensor": T_BELOW}))
    src = open_source(f"cam:{video}+serial:loop://?model=ld06&timeout=0.3&extrinsics={ext}")
    with pytest.raises(SourceError, match="no LD06 packet from loop:// in 0.3 s"):
        next(iter(src))
    src.close()


def test_live_camera_that_disappears_and_returns_reconnects_and_frames_resume():
    """A real OpenCV capture on a /dev path (a video file in /dev/shm): remove it, the reader thread loses it and
    retries with backoff while the iterator waits; put it back, frames come again. stop() ends the wait."""
    import threading
    import uuid
    from pathlib import Path

    path = Path("/dev/shm") / f"proxytta-cam-{uuid.uuid4().hex[:8]}.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    for bgr in COLOURS_BGR:
        writer.write(np.full((H, W, 3), bgr, np.uint8))
    writer.release()
    away = path.with_suffix(".away")
    src = open_source(f"cam:{path}?fx=60&timeout=0.5")
    times: list[float] = []

    def consume():
        for _ in src:
            times.append(time.monotonic())

    th = threading.Thread(target=consume, daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + 20
        while len(times) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(times) >= 3
        path.rename(away)  # unplugged
        time.sleep(1.0)  # the reader notices (reads fail, reopening fails)
        failures, gone_at, n_gone = src.reconnects, time.monotonic(), len(times)
        time.sleep(1.5)
        assert src.reconnects > failures and len(times) - n_gone <= 1  # no frames while it is gone
        away.rename(path)  # plugged back in
        deadline = time.monotonic() + 20
        while len(times) < n_gone + 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(times) >= n_gone + 3 and times[-1] > gone_at + 1.5  # frames resumed
        src.stop()
        th.join(2)
        assert not th.is_alive()  # the stop ended the iterator
    finally:
        src.close()
        for p in (path, away):
            if p.exists():
                p.unlink()


@pytest.mark.parametrize("uri, bad", [
    ("cam:0?calib=x.yaml&shfit=1", "shfit"),
    ("cam:{video}?fx=60&exposure=3", "exposure"),
])
def test_unknown_camera_query_keys_are_refused(video, uri, bad):
    with pytest.raises(SourceError, match=rf"unknown query parameter\(s\) {bad} \(known for cam: .*calib.*fx"):
        open_source(uri.format(video=video))


def test_paired_unknown_key_is_refused(tmp_path, video):
    ext = tmp_path / "T.json"
    ext.write_text(json.dumps({"T_cam_from_sensor": np.eye(4).tolist()}))
    with pytest.raises(SourceError, match=r"unknown query parameter\(s\) tolerence"):
        open_source(f"cam:{video}+serial:loop://?model=ld06&extrinsics={ext}&tolerence=0.1")
