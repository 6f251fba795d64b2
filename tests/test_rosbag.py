"""`rosbag:` sources and `record --format rosbag`, on bags written with rosbags' own ROS 1 and ROS 2 writers:
intrinsics from P or K (undistortion of raw images), the layouts real drivers give clouds and scans, NaN for no
depth, stamps read off the headers, a killed recording's leftovers."""
from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from proxytta_edge.adapters import open_source
from proxytta_edge.adapters import rosbag_io as rm
from proxytta_edge.adapters.source import SourceError
from proxytta_edge.cli import main

from conftest import REAL, TINY_STREAM

H, W = 24, 32
K = np.array([[30.0, 0, 15.5], [0, 31.0, 11.5], [0, 0, 1]])
D = np.array([0.1, -0.05, 0.001, 0.002, 0.0])
P = np.array([[27.0, 0, 16.0, 0], [0, 28.0, 12.0, 0], [0, 0, 1, 0]])  # what rectification of (K, D) gives: P ≠ K
T_CAM_FROM_LIDAR = np.array([[0, -1, 0, 0], [0, 0, -1, 0.1], [1, 0, 0, 0], [0, 0, 0, 1]], float)  # x fwd, y left
T0 = 1_700_000_000.0
PERIOD = 1 / 30
PIXELS = [(3, 4, 1.25), (10, 20, 2.5), (20, 30, 0.75), (12, 16, 4.0)]  # (row, col, depth m) the cloud lands on


def colour_at(i: int) -> np.ndarray:
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = 10 * i
    rgb[..., 1] = np.arange(W, dtype=np.uint8)[None, :] * 7
    rgb[..., 2] = np.arange(H, dtype=np.uint8)[:, None] * 9
    return rgb


def depth_mm_at(i: int) -> np.ndarray:
    return (1000 + 100 * i + np.arange(H * W).reshape(H, W)).astype(np.uint16)


def cloud_in_lidar_frame(Kc: np.ndarray = K) -> np.ndarray:
    """Points that project with Kc onto PIXELS, in the lidar's frame (and two behind the camera, which must
    vanish)."""
    cam = [((c - Kc[0, 2]) * z / Kc[0, 0], (r - Kc[1, 2]) * z / Kc[1, 1], z) for r, c, z in PIXELS]
    cam += [(0.0, 0.0, -1.0), (0.5, 0.2, -3.0)]
    cam = np.array(cam)
    return cam @ np.linalg.inv(T_CAM_FROM_LIDAR)[:3, :3].T + np.linalg.inv(T_CAM_FROM_LIDAR)[:3, 3]


def bag_messages(ts, n: int = 5, compressed: bool = False, late_depth: int | None = 3, dist=None):
    """(topic, msgtype, ns, message): a colour stream, registered depth 4 ms later (frame `late_depth`'s 40 ms
    later, so it has no partner), CameraInfo (P = [K|0], distortion `dist`, default none), and a lidar cloud at
    every second frame."""
    out = []
    for i in range(n):
        t = T0 + i * PERIOD
        hdr = rm.header(ts, t, "camera_color_optical_frame", i)
        if compressed:
            ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(colour_at(i), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 100])
            img = ts.types[rm.COMPRESSED](header=hdr, format="rgb8; jpeg compressed bgr8", data=jpg.reshape(-1))
            out.append(("/cam/color/image_raw/compressed", rm.COMPRESSED, int(t * 1e9), img))
        else:
            bgr = cv2.cvtColor(colour_at(i), cv2.COLOR_RGB2BGR)
            out.append(("/cam/color/image_raw", rm.IMAGE, int(t * 1e9), rm.image_msg(ts, hdr, bgr, "bgr8")))
        td = t + (0.04 if i == late_depth else 0.004)
        dhdr = rm.header(ts, td, "camera_color_optical_frame", i)
        if compressed:
            ok, png = cv2.imencode(".png", depth_mm_at(i))
            cfg = struct.pack("<iff", 0, 0.0, 0.0)
            dmsg = ts.types[rm.COMPRESSED](header=dhdr, format="16UC1; compressedDepth png",
                                           data=np.frombuffer(cfg + png.tobytes(), np.uint8))
            out.append(("/cam/aligned_depth_to_color/image_raw/compressedDepth", rm.COMPRESSED, int(td * 1e9), dmsg))
        else:
            out.append(("/cam/aligned_depth_to_color/image_raw", rm.IMAGE, int(td * 1e9),
                        rm.image_msg(ts, dhdr, depth_mm_at(i), "16UC1")))
        out.append(("/cam/color/camera_info", rm.CAMERA_INFO, int(t * 1e9),
                    rm.camera_info_msg(ts, hdr, K, H, W, dist)))
        if i % 2 == 0:
            chdr = rm.header(ts, t + 0.002, "lidar", i)
            out.append(("/lidar/points", rm.CLOUD, int((t + 0.002) * 1e9), rm.cloud_msg(ts, chdr, cloud_in_lidar_frame())))
    return out


def colour_stream(ts, extra, n: int = 2):
    """n rgb8 colour frames at 30 Hz and, beside each, the messages `extra(ts, t, i, header)` gives."""
    out = []
    for i in range(n):
        t = T0 + i * PERIOD
        hdr = rm.header(ts, t, "camera_color_optical_frame")
        out.append(("/cam/color/image_raw", rm.IMAGE, int(t * 1e9), rm.image_msg(ts, hdr, colour_at(i), "rgb8")))
        out += extra(ts, t, i, hdr)
    return out


def write_ros1(path: Path, messages) -> Path:
    ts = get_typestore(Stores.ROS1_NOETIC)
    with Writer1(path) as w:
        conns = {}
        for topic, mt, ns, msg in sorted(messages(ts), key=lambda m: m[2]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, mt, typestore=ts)
            w.write(conns[topic], ns, ts.serialize_ros1(msg, mt))
    return path


def write_ros2(path: Path, messages, storage=StoragePlugin.MCAP) -> Path:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Writer2(path, version=9, storage_plugin=storage) as w:
        conns = {}
        for topic, mt, ns, msg in sorted(messages(ts), key=lambda m: m[2]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, mt, typestore=ts)
            w.write(conns[topic], ns, ts.serialize_cdr(msg, mt))
    return path


@pytest.fixture
def extrinsics(tmp_path) -> Path:
    p = tmp_path / "T.json"
    p.write_text(json.dumps({"T_cam_from_sensor": T_CAM_FROM_LIDAR.tolist()}))
    return p


def check_frames(src, compressed: bool) -> None:
    # 5 colour frames: #3's depth is 40 ms off (over the 20 ms tolerance), #1 and #3 have no cloud within 20 ms
    assert len(src) == 3 and src.frames_in_bag == 5
    assert src.unmatched == {src.topics["depth"]: 1, "/lidar/points": 2}
    for f, i in zip(src, (0, 2, 4)):
        assert f.t == pytest.approx(T0 + i * PERIOD, abs=1e-6)
        assert f.meta["depth_stamp"] - f.t == pytest.approx(0.004, abs=1e-6)
        np.testing.assert_allclose(f.K, K)
        assert not f.meta["distortion"].any() and not f.meta["undistorted"] and f.meta["intrinsics"] == "K"
        if compressed:  # JPEG at quality 100: within a few levels
            assert np.abs(f.rgb.astype(int) - colour_at(i)).mean() < 2
        else:
            np.testing.assert_array_equal(f.rgb, colour_at(i))
        np.testing.assert_allclose(f.gt, depth_mm_at(i) / 1000.0, rtol=1e-6)
        # the cloud, through the extrinsics and K: exactly the chosen pixels, at their depths
        assert np.count_nonzero(f.sparse) == len(PIXELS)
        for r, c, z in PIXELS:
            assert f.sparse[r, c] == pytest.approx(z, rel=1e-5)


def test_ros1_bag_image_depth_info_cloud(tmp_path, extrinsics):
    bag = write_ros1(tmp_path / "robot.bag", bag_messages)
    uri = (f"rosbag:{bag}?image=/cam/color/image_raw&depth=/cam/aligned_depth_to_color/image_raw"
           f"&info=/cam/color/camera_info&cloud=/lidar/points&extrinsics={extrinsics}")
    with open_source(uri) as src:
        check_frames(src, compressed=False)


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_ros2_bag_compressed_image_and_depth(tmp_path, extrinsics, storage):
    bag = write_ros2(tmp_path / "robot", lambda ts: bag_messages(ts, compressed=True), storage)
    uri = (f"rosbag:{bag}?image=/cam/color/image_raw/compressed"
           f"&depth=/cam/aligned_depth_to_color/image_raw/compressedDepth&info=/cam/color/camera_info"
           f"&cloud=/lidar/points&extrinsics={extrinsics}")
    with open_source(uri) as src:
        check_frames(src, compressed=True)
    if storage == StoragePlugin.MCAP:  # the .mcap file on its own reads the same
        mcap = next(bag.glob("*.mcap"))
        with open_source(uri.replace(f"rosbag:{bag}?", f"rosbag:{mcap}?")) as src:
            check_frames(src, compressed=True)


def test_a_frame_read_on_another_thread_reads_the_same(tmp_path):
    """sqlite3 storage is bound to its thread; a service reads frames on its pump thread."""
    import threading

    bag = write_ros2(tmp_path / "robot", bag_messages, StoragePlugin.SQLITE3)
    src = open_source(f"rosbag:{bag}?image=/cam/color/image_raw&depth=/cam/aligned_depth_to_color/image_raw"
                      "&info=/cam/color/camera_info&sparse=uniform:0.1")
    got = {}
    th = threading.Thread(target=lambda: got.update(f=src[1]))
    th.start()
    th.join()
    np.testing.assert_array_equal(got["f"].rgb, src[1].rgb)
    src.close()


def test_compressed_depth_32fc1_inverse_quantisation():
    ts = get_typestore(Stores.LATEST)
    depth = np.array([[0.5, 1.0], [2.0, 0.0]], np.float32)
    q, dmax = 100.0, 10.0  # compressed_depth_image_transport's depth_quantization and depth_max
    a = q * (q + 1.0)
    b = 1.0 - a / dmax
    v = np.where(depth > 0, np.rint(a / np.where(depth > 0, depth, 1) + b), 0).astype(np.uint16)
    png = cv2.imencode(".png", v)[1].tobytes()
    msg = ts.types[rm.COMPRESSED](header=rm.header(ts, 1.0, "c"), format="32FC1; compressedDepth png",
                                  data=np.frombuffer(struct.pack("<iff", 0, a, b) + png, np.uint8))
    np.testing.assert_allclose(rm.depth(rm.COMPRESSED, msg, "/d"), depth, atol=2e-3)


def test_data_info_lists_topics_and_the_uri_to_use(tmp_path, capsys):
    bag = write_ros1(tmp_path / "robot.bag", bag_messages)
    assert main(["data", "info", f"rosbag:{bag}"]) == 0
    out = capsys.readouterr().out
    for line in ("colour", "/cam/color/image_raw", "bgr8", "depth", "16UC1", "info", "cloud", "/lidar/points"):
        assert line in out
    assert "5 msgs" in out and "Hz" in out
    uri = out.split("use ")[1].strip()
    assert main(["data", "info", f"rosbag:{bag}", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert listing["uri"] == uri
    assert {t["topic"]: (t["kind"], t["count"]) for t in listing["topics"]} == {
        "/cam/color/image_raw": ("colour", 5), "/cam/aligned_depth_to_color/image_raw": ("depth", 5),
        "/cam/color/camera_info": ("info", 5), "/lidar/points": ("cloud", 3)}
    assert uri == (f"rosbag:{bag}?image=/cam/color/image_raw&depth=/cam/aligned_depth_to_color/image_raw"
                   "&info=/cam/color/camera_info")
    with open_source(uri) as src:
        assert len(src) == 4  # the frame with the late depth is left out


@pytest.mark.parametrize("query, message", [
    ("image=/cam/color/image_rawx&depth=/cam/aligned_depth_to_color/image_raw&info=/cam/color/camera_info",
     "image=/cam/color/image_rawx: no such topic in the bag"),
    ("image=/cam/color/image_raw&info=/cam/color/camera_info", "no depth: give depth=TOPIC"),
    ("image=/cam/color/image_raw&depth=/cam/color/camera_info&info=/cam/color/camera_info",
     "depth=/cam/color/camera_info is a sensor_msgs/msg/CameraInfo"),
    ("image=/cam/color/image_raw&depth=/cam/aligned_depth_to_color/image_raw&info=/cam/color/camera_info"
     "&cloud=/lidar/points", "cloud= needs extrinsics=FILE"),
    ("image=/cam/aligned_depth_to_color/image_raw&depth=/cam/aligned_depth_to_color/image_raw&fx=1&fy=1&cx=1&cy=1",
     "encoding '16UC1' cannot be read as colour (accepted: Image rgb8, bgr8"),
])
def test_bad_bags_and_keys_are_one_line_through_the_cli(tmp_path, capsys, query, message):
    bag = write_ros1(tmp_path / "robot.bag", bag_messages)
    assert main(["data", "info", f"rosbag:{bag}?{query}"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    assert message in err, err


def test_unknown_encoding_is_named(tmp_path):
    def messages(ts):
        hdr = rm.header(ts, T0, "c")
        bayer = ts.types[rm.IMAGE](header=hdr, height=H, width=W, encoding="bayer_rggb8", is_bigendian=0, step=W,
                                   data=np.zeros(H * W, np.uint8))
        return [("/cam/raw", rm.IMAGE, int(T0 * 1e9), bayer),
                ("/cam/depth", rm.IMAGE, int(T0 * 1e9), rm.image_msg(ts, hdr, depth_mm_at(0), "16UC1"))]

    bag = write_ros2(tmp_path / "raw", messages)
    with pytest.raises(SourceError, match=r"topic /cam/raw: encoding 'bayer_rggb8' cannot be read as colour "
                                          r"\(accepted: Image rgb8, bgr8, rgba8, bgra8, mono8; CompressedImage"):
        open_source(f"rosbag:{bag}?image=/cam/raw&depth=/cam/depth&fx=30&fy=30&cx=16&cy=12")


def test_record_rosbag_of_a_stream_reads_back_exactly(tmp_path, capsys):
    out = tmp_path / "rec"
    assert main(["record", "--source", TINY_STREAM, "--out", str(out), "--format", "rosbag"]) == 0
    assert (out / "metadata.yaml").is_file() and len(list(out.glob("*.mcap"))) == 1
    assert not list(tmp_path.glob(".rec.partial-*"))
    uri = capsys.readouterr().out.split("--data ")[1].strip().strip("'")
    assert "sparse_image=/proxytta/sparse" in uri
    with open_source(TINY_STREAM) as a, open_source(uri) as b:
        assert len(a) == len(b) == 6
        for fa, fb in zip(a, b):
            np.testing.assert_array_equal(fa.rgb, fb.rgb)
            np.testing.assert_array_equal(fa.sparse, fb.sparse)  # the recorded sparse input, as it was
            np.testing.assert_array_equal(fa.gt, fb.gt)
            np.testing.assert_allclose(fa.K, fb.K, rtol=1e-12)
            assert fb.t == pytest.approx(fa.t, abs=1e-6)


def test_replay_of_a_bag_recorded_from_tum_gives_the_tum_mae(tiny_bundle, tmp_path, capsys):
    if not REAL.is_dir():
        pytest.skip(f"real samples absent: {REAL}")
    tum = f"tum:{REAL / 'tum_fr1_rpy_late'}?frames=0:4&sparse=harris:40"
    out = tmp_path / "tum_bag"
    assert main(["record", "--source", f"{tum}&size=48x64", "--out", str(out), "--format", "rosbag"]) == 0
    bag = (f"rosbag:{out}?image=/camera/color/image_raw&depth=/camera/depth/image&info=/camera/color/camera_info"
           "&sparse=harris:40")  # the sparse input re-sampled from the recorded depth, as the tum: source does
    summaries = []
    for data in (tum, bag):
        capsys.readouterr()
        assert main(["replay", "--bundle", str(tiny_bundle), "--data", data, "--methods", "none,nearest",
                     "--trials", "2", "--quiet", "--json"]) == 0
        summaries.append(json.loads(capsys.readouterr().out.strip().splitlines()[-1]))
    a, b = summaries
    assert a["frames"] == b["frames"] == 4
    for name in ("none", "nearest"):  # the network and a fill of the sparse points: same frames, same samples
        assert b["methods"][name]["mae_mm"] == a["methods"][name]["mae_mm"]
        assert a["methods"][name]["mae_mm"]["mean"] > 0 and a["methods"][name]["mae_mm"]["std"] > 0


def test_laser_scan_projects_through_the_extrinsics(tmp_path, extrinsics):
    """A planar scan (ROS: x forward, y left) 10 cm below the camera: the beams land on the row 0.1 m below the
    optical axis at each range, at the column of their bearing."""
    beams = [(0.0, 2.0), (0.2, 3.0), (-0.3, 1.5)]  # (angle rad, range m) that fall inside the image
    angle_min, inc = -0.3, 0.1
    angles = angle_min + inc * np.arange(8)
    ranges = np.full(8, np.inf, np.float32)  # inf: no return
    for a, r in beams:
        ranges[int(round((a - angle_min) / inc))] = r
    ranges[1] = 0.05  # below range_min: dropped

    def depth_and_scan(ts, t, i, hdr):
        scan = ts.types[rm.SCAN](header=rm.header(ts, t + 0.001, "laser"), angle_min=angle_min,
                                 angle_max=angle_min + 7 * inc, angle_increment=inc, time_increment=0.0,
                                 scan_time=0.1, range_min=0.1, range_max=12.0, ranges=ranges,
                                 intensities=np.zeros(8, np.float32))
        return [("/cam/depth", rm.IMAGE, int(t * 1e9),
                 rm.image_msg(ts, hdr, depth_mm_at(i).astype(np.float32) / 1000, "32FC1")),
                ("/scan", rm.SCAN, int((t + 0.001) * 1e9), scan)]

    bag = write_ros2(tmp_path / "scan", lambda ts: colour_stream(ts, depth_and_scan))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    with open_source(f"rosbag:{bag}?image=/cam/color/image_raw&depth=/cam/depth&scan=/scan&extrinsics={extrinsics}"
                     f"&fx={fx}&fy={fy}&cx={cx}&cy={cy}") as src:
        f = src[1]
        assert f.meta["scan_dt"] == pytest.approx(0.001, abs=1e-6)
        np.testing.assert_allclose(f.gt, depth_mm_at(1) / 1000.0, rtol=1e-6)
        assert np.count_nonzero(f.sparse) == len(beams)
        for a, r in beams:  # camera point (−r·sin a, 0.1, r·cos a)
            z = r * np.cos(a)
            col, row = int(round(fx * -r * np.sin(a) / z + cx)), int(round(fy * 0.1 / z + cy))
            assert f.sparse[row, col] == pytest.approx(z, rel=1e-5)


def test_a_rewritten_bag_is_indexed_anew(tmp_path):
    """replay opens the source once per trial: the stamps of an unchanged bag are kept, a changed bag is read again."""
    from proxytta_edge.adapters.readers import rosbag

    uri = (f"rosbag:{tmp_path / 'r.bag'}?image=/cam/color/image_raw&depth=/cam/aligned_depth_to_color/image_raw"
           "&info=/cam/color/camera_info&sparse=uniform:0.1")
    write_ros1(tmp_path / "r.bag", lambda ts: bag_messages(ts, n=5))
    with open_source(uri) as a, open_source(uri) as b:
        assert len(a) == len(b) == 4 and len(rosbag._SCANS) >= 1
        assert a._entries is b._entries  # the second open reused the first one's pass
    (tmp_path / "r.bag").unlink()
    write_ros1(tmp_path / "r.bag", lambda ts: bag_messages(ts, n=8, late_depth=None))
    with open_source(uri) as c:
        assert len(c) == 8


# -- intrinsics: P for rectified images, K (and undistortion) for raw ones ----------------------------------
RAW, RECT = "/cam/color/image_raw", "/cam/color/image_rect_color"


def calibrated_messages(ts, model: str = "plumb_bob", dist=D, p=P):
    """A raw and a rectified colour topic sharing one CameraInfo with P ≠ K and D ≠ 0; registered 32FC1 depth,
    a sparse image, and two clouds: one that lands on PIXELS through K, one through P[:3,:3]."""
    sparse = np.zeros((H, W), np.float32)
    for r, c, z in PIXELS:
        sparse[r, c] = z
    out = []
    for i in range(2):
        t = T0 + i * PERIOD
        ns = int(t * 1e9)
        hdr = rm.header(ts, t, "camera_color_optical_frame")
        for topic in (RAW, RECT):
            out.append((topic, rm.IMAGE, ns, rm.image_msg(ts, hdr, colour_at(i), "rgb8")))
        out.append(("/cam/depth", rm.IMAGE, ns, rm.image_msg(ts, hdr, depth_mm_at(i) / np.float32(1000), "32FC1")))
        out.append(("/cam/sparse", rm.IMAGE, ns, rm.image_msg(ts, hdr, sparse, "32FC1")))
        out.append(("/cam/color/camera_info", rm.CAMERA_INFO, ns,
                    rm.camera_info_msg(ts, hdr, K, H, W, dist, model=model, P=p)))
        for name, Kc in (("/lidar/k", K), ("/lidar/p", p[:, :3]))[:2 if p.any() else 1]:  # no cloud through P = 0
            out.append((name, rm.CLOUD, ns, rm.cloud_msg(ts, rm.header(ts, t, "lidar"), cloud_in_lidar_frame(Kc))))
    return out


def _calibrated_uri(bag: Path, image: str, extra: str = "") -> str:
    return f"rosbag:{bag}?image={image}&depth=/cam/depth&info=/cam/color/camera_info{extra}"


def test_rectified_topic_takes_p_and_says_so(tmp_path, extrinsics, caplog):
    bag = write_ros2(tmp_path / "cal", calibrated_messages)
    with caplog.at_level("WARNING"):
        src = open_source(_calibrated_uri(bag, RECT, f"&cloud=/lidar/p&extrinsics={extrinsics}"))
    assert "P[:3,:3] (fx 27, fy 28, cx 16, cy 12) differs from K (fx 30, fy 31, cx 15.5, cy 11.5)" in caplog.text
    assert f"{RECT} is read as rectified: intrinsics from P" in caplog.text
    with src:
        f = src[0]
    np.testing.assert_allclose(f.K, P[:, :3])
    assert f.meta["rectified"] and f.meta["intrinsics"] == "P" and not f.meta["undistorted"]
    np.testing.assert_array_equal(f.rgb, colour_at(0))  # a rectified image is used as it is
    assert np.count_nonzero(f.sparse) == len(PIXELS)  # the cloud through P lands on its pixels
    for r, c, z in PIXELS:
        assert f.sparse[r, c] == pytest.approx(z, rel=1e-5)


def test_raw_topic_takes_k_and_is_undistorted(tmp_path, extrinsics, caplog):
    bag = write_ros2(tmp_path / "cal", calibrated_messages)
    with caplog.at_level("WARNING"):
        src = open_source(_calibrated_uri(bag, RAW, f"&cloud=/lidar/k&extrinsics={extrinsics}"))
    assert f"{RAW} is read as raw: intrinsics from K, undistorted with D (give rectified=1" in caplog.text
    with src:
        f = src[1]
    np.testing.assert_allclose(f.K, K)
    assert f.meta["intrinsics"] == "K" and f.meta["undistorted"] and not f.meta["rectified"]
    np.testing.assert_allclose(f.meta["distortion"], D)
    mx, my = cv2.initUndistortRectifyMap(K, D, None, K, (W, H), cv2.CV_32FC1)
    np.testing.assert_array_equal(f.rgb, cv2.remap(colour_at(1), mx, my, cv2.INTER_LINEAR))
    assert np.abs(f.rgb.astype(int) - cv2.undistort(colour_at(1), K, D)).max() <= 4  # its fixed-point maps
    assert np.abs(f.rgb.astype(int) - colour_at(1)).max() > 10  # and not the raw image
    gt = depth_mm_at(1) / np.float32(1000)
    np.testing.assert_array_equal(f.gt, cv2.remap(gt, mx, my, cv2.INTER_NEAREST))  # nearest: no depth invented
    assert set(np.unique(f.gt[f.gt > 0])) <= set(np.unique(gt))
    for r, c, z in PIXELS:  # the cloud through K, into the undistorted image
        assert f.sparse[r, c] == pytest.approx(z, rel=1e-5)


def test_raw_sparse_image_is_undistorted_point_by_point(tmp_path):
    wide = np.array([-0.25, 0.05, 0, 0, 0])  # barrel distortion: the corner points move by a pixel or more
    bag = write_ros2(tmp_path / "cal", lambda ts: calibrated_messages(ts, dist=wide))
    with open_source(_calibrated_uri(bag, RAW, "&sparse_image=/cam/sparse")) as src:
        f = src[0]
    assert np.count_nonzero(f.sparse) == len(PIXELS)  # every point moved, none dropped or copied
    moved = 0
    for r, c, z in PIXELS:
        x, y = cv2.undistortPoints(np.array([[[c, r]]], np.float64), K, wide).reshape(2)
        row, col = int(np.floor(K[1, 1] * y + K[1, 2] + 0.5)), int(np.floor(K[0, 0] * x + K[0, 2] + 0.5))
        assert f.sparse[row, col] == z
        moved += (row, col) != (r, c)
    assert moved == 2


@pytest.mark.parametrize("topic, rectified", [
    ("/camera/color/image_rect_color", True), ("/zed/left/image_rect_color/compressed", True),
    ("/camera/infra1/image_rect_raw", True), ("/stereo/left/rect/image", True), ("/cam/image_rect", True),
    ("/camera/color/image_raw", False), ("/camera/image_color", False), ("/direct/image_raw", False),
    ("/camera/rectangle/image", False)])
def test_a_topics_name_says_whether_it_is_rectified(topic, rectified):
    from proxytta_edge.adapters.readers.rosbag import rectified_by_name

    assert rectified_by_name(topic) is rectified


def test_rectified_key_overrides_the_name(tmp_path, caplog):
    bag = write_ros2(tmp_path / "cal", calibrated_messages)
    with open_source(_calibrated_uri(bag, RECT, "&rectified=0")) as src:
        f = src[0]
        np.testing.assert_allclose(f.K, K)
        assert f.meta["undistorted"]
    with open_source(_calibrated_uri(bag, RAW, "&rectified=yes")) as src:
        np.testing.assert_allclose(src[0].K, P[:, :3])
    with pytest.raises(SourceError, match="'rectified' must be 1 or 0"):
        open_source(_calibrated_uri(bag, RAW, "&rectified=maybe"))


@pytest.mark.parametrize("model, dist, p, message", [
    ("double_sphere", np.array([0.1, 0.2, 0, 0, 0]), P,
     "distortion model 'double_sphere' with D ≠ 0 on the raw image /cam/color/image_raw: the kit undistorts"),
    ("plumb_bob", D, np.zeros((3, 4)), None),
])
def test_what_cannot_be_read_right_is_refused(tmp_path, capsys, model, dist, p, message):
    bag = write_ros2(tmp_path / "cal", lambda ts: calibrated_messages(ts, model, dist, p))
    image = RAW if message else RECT  # the zero P: a rectified topic without a projection matrix
    assert main(["data", "info", _calibrated_uri(bag, image)]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    assert (message or "P[:3,:3] (rectified image; give rectified=0 for a raw one): expected intrinsics") in err, err


def test_equidistant_raw_topic_is_undistorted_with_the_fisheye_model(tmp_path):
    fish = np.array([0.05, -0.01, 0.002, 0.0])
    bag = write_ros2(tmp_path / "cal", lambda ts: calibrated_messages(ts, "equidistant", fish))
    with open_source(_calibrated_uri(bag, RAW)) as src:
        f = src[0]
    mx, my = cv2.fisheye.initUndistortRectifyMap(K, fish, np.eye(3), K, (W, H), cv2.CV_32FC1)
    want = cv2.remap(colour_at(0), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    assert np.abs(f.rgb.astype(int) - want).max() <= 1 and f.meta["undistorted"]


# -- clouds and scans as real drivers send them -------------------------------------------------------------
# name: (fields as (name, offset, datatype), point_step, height, row padding bytes); datatypes 2 u8, 4 u16,
# 6 u32, 7 f32, 8 f64
LAYOUTS = {
    "velodyne-22": ([("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4),
                     ("time", 18, 7)], 22, 1, 0),
    "pcl-xyzi-32": ([("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("ring", 20, 4),
                     ("t", 24, 6)], 32, 1, 0),
    "ouster-48-organised": ([("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("t", 20, 6),
                             ("reflectivity", 24, 4), ("ring", 26, 4), ("ambient", 28, 4), ("range", 32, 6)],
                            48, 4, 0),
    "xyzi-16-organised-padded": ([("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)], 16, 3, 8),
    "float64-xyz-32": ([("x", 0, 8), ("y", 8, 8), ("z", 16, 8), ("intensity", 24, 7), ("ring", 28, 2)], 32, 1, 0),
}
_NP = {2: "u1", 4: "<u2", 6: "<u4", 7: "<f4", 8: "<f8"}


def layout_cloud(ts, hdr, points: np.ndarray, layout: str, drop_last_padding: bool = False):
    """A PointCloud2 of `points` (plus NaN points of no return) in a driver's layout, built from rosbags'
    own PointField / PointCloud2 classes; extra fields hold junk that must not leak into x, y, z."""
    fields, step, height, pad = LAYOUTS[layout]
    pts = np.concatenate([points, np.full((3, 3), np.nan)])
    width = -(-len(pts) // height)
    pts = np.concatenate([pts, np.full((width * height - len(pts), 3), np.nan)])
    dt = np.dtype({"names": [f[0] for f in fields], "formats": [_NP[f[2]] for f in fields],
                   "offsets": [f[1] for f in fields], "itemsize": step})
    arr = np.zeros(width * height, dt)
    for name, _, kind in fields:
        arr[name] = pts[:, "xyz".index(name)] if name in ("x", "y", "z") else 7 if kind < 7 else 0.5
    row_step = width * step + pad
    rows = np.zeros((height, row_step), np.uint8)
    rows[:, :width * step] = arr.view(np.uint8).reshape(height, width * step)
    rows[:, width * step:] = 0xAB  # padding garbage
    data = rows.reshape(-1)[:height * row_step - (pad if drop_last_padding else 0)]
    field = ts.types["sensor_msgs/msg/PointField"]
    return ts.types[rm.CLOUD](header=hdr, height=height, width=width, is_bigendian=False, point_step=step,
                              row_step=row_step, data=data, is_dense=False,
                              fields=[field(name=n, offset=o, datatype=d, count=1) for n, o, d in fields])


def _cloud_bag(tmp_path: Path, layout: str, ros1: bool, **kw) -> Path:
    def messages(ts):
        return colour_stream(ts, lambda ts, t, i, hdr: [
            ("/points", rm.CLOUD, int(t * 1e9),
             layout_cloud(ts, rm.header(ts, t, "lidar"), cloud_in_lidar_frame(), layout, **kw))])
    return write_ros1(tmp_path / "c.bag", messages) if ros1 else write_ros2(tmp_path / "c", messages)


@pytest.mark.parametrize("ros1", [False, True], ids=["ros2", "ros1"])
@pytest.mark.parametrize("layout", LAYOUTS)
def test_point_clouds_of_real_layouts(tmp_path, extrinsics, layout, ros1):
    bag = _cloud_bag(tmp_path, layout, ros1)
    uri = f"rosbag:{bag}?image=/cam/color/image_raw&cloud=/points&extrinsics={extrinsics}" \
          f"&fx={K[0, 0]}&fy={K[1, 1]}&cx={K[0, 2]}&cy={K[1, 2]}"
    with open_source(uri) as src:
        f = src[1]
    assert np.count_nonzero(f.sparse) == len(PIXELS)  # NaN points and padding bytes gone
    for r, c, z in PIXELS:
        assert f.sparse[r, c] == pytest.approx(z, rel=1e-5)


def test_a_cloud_whose_last_row_lacks_its_padding_reads(tmp_path):
    ts = get_typestore(Stores.LATEST)
    msg = layout_cloud(ts, rm.header(ts, T0, "l"), np.array([[1.0, 2.0, 3.0]]), "xyzi-16-organised-padded",
                       drop_last_padding=True)
    np.testing.assert_allclose(rm.cloud_points(msg, "/p"), [[1.0, 2.0, 3.0]])


@pytest.mark.parametrize("change, message", [
    ({"data": np.zeros(10, np.uint8)}, "PointCloud2 of 2×3 points (point_step 16, row_step 40) needs 112 data bytes, has 10"),
    ({"point_step": 8}, "PointCloud2 point_step 8 is shorter than its x/y/z fields (they end at byte 12)"),
    ({"row_step": 16}, "PointCloud2 row_step 16 is shorter than width 2 × point_step 16"),
])
def test_a_cloud_that_does_not_hold_its_points_is_refused(change, message):
    ts = get_typestore(Stores.LATEST)
    msg = layout_cloud(ts, rm.header(ts, T0, "l"), np.array([[1.0, 2.0, 3.0]]), "xyzi-16-organised-padded")
    for k, v in change.items():
        setattr(msg, k, v)
    with pytest.raises(SourceError, match=r"^topic /p: " + message.replace("(", r"\(").replace(")", r"\)")):
        rm.cloud_points(msg, "/p")


def test_laser_scan_drops_nan_inf_and_out_of_range_returns():
    ts = get_typestore(Stores.LATEST)
    ranges = np.array([1.0, np.nan, np.inf, -np.inf, 0.05, 12.5, 11.9, 0.1], np.float32)
    scan = ts.types[rm.SCAN](header=rm.header(ts, T0, "laser"), angle_min=-0.4, angle_max=0.3, angle_increment=0.1,
                             time_increment=0.0, scan_time=0.1, range_min=0.1, range_max=12.0, ranges=ranges,
                             intensities=np.zeros(8, np.float32))
    angles, r = rm.scan_arrays(scan)
    np.testing.assert_allclose(angles, -0.4 + 0.1 * np.arange(8))
    np.testing.assert_allclose(r, [1.0, 0, 0, 0, 0, 0, 11.9, 0.1], rtol=1e-6)


# -- the index pass reads stamps, not payloads -------------------------------------------------------------
@pytest.mark.parametrize("little", [True, False])
def test_raw_stamp_reads_the_header_of_either_serialisation(little):
    for store, ros2 in ((Stores.ROS2_HUMBLE, True), (Stores.ROS1_NOETIC, False)):
        ts = get_typestore(store)
        msg = rm.image_msg(ts, rm.header(ts, T0 + 0.123456789, "cam", 7), colour_at(0), "rgb8")
        raw = ts.serialize_cdr(msg, rm.IMAGE, little_endian=little) if ros2 else ts.serialize_ros1(msg, rm.IMAGE)
        assert rm.raw_stamp(raw, ros2) == rm.stamp_of(msg) == pytest.approx(T0 + 0.123456789, abs=1e-9)


def test_opening_a_bag_decodes_no_image_but_each_topics_first(tmp_path, extrinsics, monkeypatch):
    from rosbags.highlevel import AnyReader

    decoded: dict[str, int] = {}
    real = AnyReader.deserialize

    def counting(self, raw, typ):
        decoded[typ] = decoded.get(typ, 0) + 1
        return real(self, raw, typ)

    bag = write_ros2(tmp_path / "robot", lambda ts: bag_messages(ts, n=8, late_depth=None))
    monkeypatch.setattr(AnyReader, "deserialize", counting)
    src = open_source(f"rosbag:{bag}?image=/cam/color/image_raw&depth=/cam/aligned_depth_to_color/image_raw"
                      f"&info=/cam/color/camera_info&cloud=/lidar/points&extrinsics={extrinsics}")
    assert decoded == {rm.IMAGE: 2, rm.CAMERA_INFO: 8}  # colour's and depth's first message; CameraInfo each
    with src:
        assert len(src) == 4 and src[3].t == pytest.approx(T0 + 6 * PERIOD, abs=1e-6)


# -- what `record --format rosbag` writes, and `data info` on it ---------------------------------------------
def _raw_topic(bag: Path, topic: str) -> list[np.ndarray]:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == topic]
        return [np.frombuffer(bytes(r.deserialize(raw, c.msgtype).data), "<f4")
                for c, _, raw in r.messages(connections=conns)]


def test_record_rosbag_writes_no_data_as_nan(tmp_path):
    out = tmp_path / "rec"
    assert main(["record", "--source", TINY_STREAM, "--out", str(out), "--format", "rosbag"]) == 0
    with open_source(TINY_STREAM) as src:
        frames = list(src)
    for topic, of in (("/proxytta/sparse", "sparse"), ("/camera/depth/image", "gt")):
        stored = _raw_topic(out, topic)
        assert len(stored) == len(frames)
        for f, d in zip(frames, stored):
            want = getattr(f, of).reshape(-1)
            assert (want == 0).any() or of == "gt"  # the synthetic gt is dense
            np.testing.assert_array_equal(np.isnan(d), want == 0)  # REP 118: NaN is no data, never 0
            np.testing.assert_array_equal(d[want > 0], want[want > 0])


def test_depth_reads_nan_and_zero_as_no_data():
    ts = get_typestore(Stores.LATEST)
    d = np.array([[np.nan, 0.0, 1.5], [np.inf, -1.0, 2.0]], np.float32)
    got = rm.depth(rm.IMAGE, rm.image_msg(ts, rm.header(ts, T0, "c"), d, "32FC1"), "/d")
    np.testing.assert_array_equal(got, [[0, 0, 1.5], [0, 0, 2.0]])


def test_data_info_on_a_recorded_bag_prints_the_uri_record_printed(tmp_path, capsys):
    out = tmp_path / "rec"
    assert main(["record", "--source", TINY_STREAM, "--out", str(out), "--format", "rosbag"]) == 0
    recorded = capsys.readouterr().out.split("--data ")[1].strip().strip("'")
    assert main(["data", "info", f"rosbag:{out}", "--json"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    listing = json.loads(printed[-1])
    kinds = {t["topic"]: t["kind"] for t in listing["topics"]}
    assert kinds["/proxytta/sparse"] == "sparse" and kinds["/camera/depth/image"] == "depth"
    assert listing["uri"] == recorded and "sparse_image=/proxytta/sparse" in recorded
    assert any(line.startswith("  sparse ") and "/proxytta/sparse" in line for line in printed)
    with open_source(TINY_STREAM) as a, open_source(listing["uri"]) as b:  # replays the recorded sparse input
        for fa, fb in zip(a, b):
            np.testing.assert_array_equal(fa.sparse, fb.sparse)


# -- a killed recording's leftovers -------------------------------------------------------------------------
def test_a_killed_recordings_partial_folder_is_cleaned_and_a_reused_pid_is_no_error(tmp_path, capsys):
    """SIGKILL a process while it records a bag: its `.OUT.partial-PID` stays; one with this process's own pid
    stands for a dead writer whose pid this process now has. The next `record` removes both and writes OUT."""
    out = tmp_path / "rec"
    code = f"""
from proxytta_edge.adapters import open_source
from proxytta_edge.adapters.rosbag_io import RosbagWriter
w = RosbagWriter({str(out)!r})
for f in open_source("synthetic:indoor?frames=1000&size=48x64&sparse=uniform:0.02"):
    w.write(f)
    print(w.count, flush=True)
"""
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "1"  # it has written a frame
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    dead = tmp_path / f".rec.partial-{proc.pid}"
    assert dead.is_dir() and not out.exists()
    mine = tmp_path / f".rec.partial-{os.getpid()}"
    (mine / "rec").mkdir(parents=True)
    (mine / "rec" / "junk.mcap").write_bytes(b"half a bag")
    assert main(["record", "--source", TINY_STREAM, "--out", str(out), "--format", "rosbag"]) == 0
    assert "Traceback" not in capsys.readouterr().err
    assert not dead.exists() and not mine.exists() and not list(tmp_path.glob(".rec.partial-*"))
    with open_source(rm.recorded_uri(str(out))) as src:
        assert len(src) == 6


def test_a_live_recording_to_the_same_path_is_refused(tmp_path, capsys):
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / f".rec.partial-{proc.pid}").mkdir()
        assert main(["record", "--source", TINY_STREAM, "--out", str(tmp_path / "rec"), "--format", "rosbag"]) == 1
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and f"process {proc.pid} is recording to it" in err
        assert (tmp_path / f".rec.partial-{proc.pid}").is_dir()  # a live writer's folder stays
    finally:
        proc.kill()
        proc.wait()


def test_scan_speed_tool_times_opening_a_bag(tmp_path, capsys):
    """tools/rosbag_scan_speed.py (the figure in docs/ROS.md), on a small bag."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    try:
        import rosbag_scan_speed
    finally:
        sys.path.pop(0)
    assert rosbag_scan_speed.main(["--frames", "20", "--size", "12x16", "--repeats", "2",
                                   "--bag", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "frames paired: 20" in out and "open (stamp scan) s:" in out
