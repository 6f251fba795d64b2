"""`rosbag:` sources and `record --format rosbag`, on bags written with rosbags' own ROS 1 and ROS 2 writers."""
from __future__ import annotations

import json
import struct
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


def cloud_in_lidar_frame() -> np.ndarray:
    """Points that project onto PIXELS, in the lidar's frame (and two behind the camera, which must vanish)."""
    cam = [((c - K[0, 2]) * z / K[0, 0], (r - K[1, 2]) * z / K[1, 1], z) for r, c, z in PIXELS]
    cam += [(0.0, 0.0, -1.0), (0.5, 0.2, -3.0)]
    cam = np.array(cam)
    return cam @ np.linalg.inv(T_CAM_FROM_LIDAR)[:3, :3].T + np.linalg.inv(T_CAM_FROM_LIDAR)[:3, 3]


def bag_messages(ts, n: int = 5, compressed: bool = False, late_depth: int | None = 3):
    """(topic, msgtype, ns, message): a colour stream, registered depth 4 ms later (frame `late_depth`'s 40 ms
    later, so it has no partner), CameraInfo, and a lidar cloud at every second frame."""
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
                    rm.camera_info_msg(ts, hdr, K, H, W, D)))
        if i % 2 == 0:
            chdr = rm.header(ts, t + 0.002, "lidar", i)
            out.append(("/lidar/points", rm.CLOUD, int((t + 0.002) * 1e9), rm.cloud_msg(ts, chdr, cloud_in_lidar_frame())))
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
        np.testing.assert_allclose(f.meta["distortion"], D)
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

    def messages(ts):
        out = []
        for i in range(2):
            t = T0 + i * PERIOD
            hdr = rm.header(ts, t, "camera_color_optical_frame")
            out.append(("/cam/color/image_raw", rm.IMAGE, int(t * 1e9), rm.image_msg(ts, hdr, colour_at(i), "rgb8")))
            out.append(("/cam/depth", rm.IMAGE, int(t * 1e9),
                        rm.image_msg(ts, hdr, depth_mm_at(i).astype(np.float32) / 1000, "32FC1")))
            scan = ts.types[rm.SCAN](header=rm.header(ts, t + 0.001, "laser"), angle_min=angle_min,
                                     angle_max=angle_min + 7 * inc, angle_increment=inc, time_increment=0.0,
                                     scan_time=0.1, range_min=0.1, range_max=12.0, ranges=ranges,
                                     intensities=np.zeros(8, np.float32))
            out.append(("/scan", rm.SCAN, int((t + 0.001) * 1e9), scan))
        return out

    bag = write_ros2(tmp_path / "scan", messages)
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
