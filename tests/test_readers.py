"""Dataset readers on the real samples in ../shared/data/real and on small hand-made layouts in tmp_path."""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from proxytta_edge.adapters import SourceError, open_source
from proxytta_edge.adapters.readers.kitti import project_scan, split_holdout
from proxytta_edge.adapters.readers.sevenscenes import edge_agreement
from proxytta_edge.adapters.readers.tum import associate

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
FAST = "sparse=uniform:0.005"  # a cheap sampler where the test is not about sparse sampling


@pytest.fixture
def real() -> Path:
    if not REAL.is_dir():
        pytest.skip(f"real samples folder {REAL} absent")
    return REAL


def _valid(d: np.ndarray) -> np.ndarray:
    return d[d > 0]


# ---------------------------------------------------------------- TUM

def test_tum_association_and_frames(real):
    src = open_source(f"tum:{real / 'tum_fr1_desk'}?{FAST}")
    assert len(src) == 9
    dts = [r["depth_dt"] for r in src.records]
    assert max(dts) < 0.02 and min(dts) > 0.005  # stamps differ by a few ms, never 0
    stamps = [r["rgb_stamp"] for r in src.records]
    assert stamps == sorted(stamps) and stamps[0] == pytest.approx(1305031453.359684)
    assert len({r["depth_file"] for r in src.records}) == 9  # each depth used once
    # the sequence's own associate.txt pairs its first two frames the same way
    pairs = [ln.split() for ln in (real / "tum_fr1_desk" / "associate.txt").read_text().splitlines() if ln.strip()]
    for (_, rgb, _, depth), rec in zip(pairs, src.records):
        assert (rec["rgb_file"], rec["depth_file"]) == (rgb, depth)
    f = src[0]
    assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8
    assert f.t == pytest.approx(1305031453.359684)
    np.testing.assert_allclose(f.K, [[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
    v = _valid(f.gt)
    assert 0.7 < v.min() < 1.0 and 1.8 < v.max() < 2.5  # desk scene, Kinect range
    assert 0.75 < v.size / f.gt.size < 0.9
    assert np.all(f.gt[f.sparse > 0] == f.sparse[f.sparse > 0])  # samples copy gt exactly
    assert f.meta["pose"].shape == (4, 4) and abs(f.meta["pose_stamp"] - f.t) <= 0.02
    np.testing.assert_allclose(f.meta["pose"][:3, :3] @ f.meta["pose"][:3, :3].T, np.eye(3), atol=1e-6)


def test_tum_default_sampler_is_harris(real):
    f = open_source(f"tum:{real / 'tum_fr1_desk'}?frames=0:1")[0]
    n = np.count_nonzero(f.sparse)
    assert 1400 <= n <= 1536  # round(0.005·640·480) = 1536 Harris points
    assert np.all(f.sparse[f.sparse > 0] == f.gt[f.sparse > 0])


def test_associate_greedy_smallest_first():
    a = np.array([0.0, 0.030, 0.060])
    b = np.array([0.016, 0.029, 0.2])
    # 0.030↔0.029 (1 ms) is taken first; 0.0↔0.016 is then still free; 0.060 has nothing within 0.02 s
    assert associate(a, b) == [(0, 0), (1, 1)]


def test_tum_camera_and_undistort(real, tmp_path):
    plain = open_source(f"tum:{real / 'tum_fr1_desk'}?frames=0:1&{FAST}")[0]
    und = open_source(f"tum:{real / 'tum_fr1_desk'}?frames=0:1&undistort=1&{FAST}")[0]
    np.testing.assert_array_equal(und.K, plain.K)
    assert und.rgb.shape == plain.rgb.shape
    assert np.abs(und.rgb.astype(int) - plain.rgb).mean() > 2  # fr1 has strong radial distortion
    # nearest remap: every undistorted depth is one of the original values
    assert np.isin(_valid(und.gt)[::97], _valid(plain.gt)).all()
    fr3 = open_source(f"tum:{real / 'tum_fr1_desk'}?camera=fr3&frames=0:1&{FAST}")[0]
    assert fr3.K[0, 0] == 535.4 and fr3.K[1, 2] == 247.6
    anon = tmp_path / "sequence"
    shutil.copytree(real / "tum_fr1_desk", anon)
    with pytest.raises(SourceError, match=r"\?camera="):
        open_source(f"tum:{anon}")
    assert open_source(f"tum:{anon}?camera=freiburg2&{FAST}")[0].K[0, 0] == 520.9


# ---------------------------------------------------------------- NYU, 7-Scenes, GraspNet

def test_nyu_demo(real):
    src = open_source(f"nyu:{real / 'nyu_v2' / 'metric3d_nyu_demo'}?{FAST}")
    assert len(src) == 3
    assert [src[i].meta["nyu_index"] for i in range(3)] == [0, 50, 100]
    for f in src:
        assert f.rgb.shape == (480, 640, 3)
        np.testing.assert_allclose(f.K[[0, 1, 0, 1], [0, 1, 2, 2]], [518.8579, 519.46961, 325.58245, 253.73617])
        v = _valid(f.gt)
        assert 0.6 < v.min() < 1.5 and 6.0 < v.max() < 8.5
        assert 0.65 < v.size / f.gt.size < 0.76
        assert not f.gt[:40].any() and not f.gt[473:].any() and not f.gt[:, :28].any()  # the 0 border


def test_nyu_flat_folder_default_K(real, tmp_path):
    demo = real / "nyu_v2" / "metric3d_nyu_demo"
    for p in [*(demo / "rgb").iterdir(), *(demo / "depth").iterdir()]:
        shutil.copy(p, tmp_path)  # both kinds side by side, no test_annotations.json
    (tmp_path / "rgb_00200.jpg").write_bytes((demo / "rgb" / "rgb_00000.jpg").read_bytes())
    with pytest.raises(SourceError, match="rgb_00200.jpg' has no matching 'sync_depth_00200.png'"):
        open_source(f"nyu:{tmp_path}")
    (tmp_path / "rgb_00200.jpg").unlink()
    src = open_source(f"nyu:{tmp_path}?{FAST}")
    assert len(src) == 3
    f = src[2]
    assert f.meta["nyu_index"] == 100 and f.meta["K_note"] == "NYU v2 default intrinsics"
    assert f.K[1, 1] == 519.46961 and _valid(f.gt).max() == pytest.approx(6.446)


def test_nyu_single_frame(real):
    src = open_source(f"nyu:{real / 'nyu_v2' / 'unidepth_demo'}?{FAST}")
    assert len(src) == 1
    f = src[0]
    assert f.rgb.shape == (480, 640, 3) and f.K.dtype == np.float64
    assert f.K[0, 0] == pytest.approx(518.8579, abs=1e-3) and f.meta["K_note"] == "intrinsics.npy"
    assert _valid(f.gt).max() == pytest.approx(10.0)  # clipped at 10 m
    assert 0.6 < np.count_nonzero(f.gt) / f.gt.size < 0.75


def test_sevenscenes_few_frames(real):
    src = open_source(f"7scenes:{real / 'sevenscenes_redkitchen'}?{FAST}")
    assert len(src) == 500
    for i in (0, 499):
        f = src[i]
        assert f.rgb.shape == (480, 640, 3)
        assert f.t == pytest.approx(i / 30)
        np.testing.assert_array_equal(f.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
        v = _valid(f.gt)
        assert 0.5 < v.min() and v.max() < 4.5 and 0.8 < v.size / f.gt.size < 0.95
        assert f.meta["pose"].shape == (4, 4)
        np.testing.assert_allclose(f.meta["pose"][3], [0, 0, 0, 1])


def test_sevenscenes_invalid_values_and_intrinsics(real, tmp_path):
    seq = tmp_path / "seq-01"
    seq.mkdir()
    shutil.copy(real / "sevenscenes_redkitchen" / "frame-000000.color.jpg", seq)
    depth = np.full((480, 640), 1500, np.uint16)
    depth[0, :10] = 65535
    depth[1, :10] = 0
    cv2.imwrite(str(seq / "frame-000000.depth.png"), depth)
    with pytest.raises(SourceError, match="camera-intrinsics.txt.*fx=585"):
        open_source(f"7scenes:{seq}")
    f = open_source(f"7scenes:{seq}?fx=585&fy=585&cx=320&cy=240&{FAST}")[0]
    assert not f.gt[:2, :10].any() and f.gt[2, 0] == pytest.approx(1.5)
    assert "pose" not in f.meta  # no pose file: no pose
    with pytest.raises(SourceError, match="pick a sequence"):
        open_source(f"7scenes:{tmp_path}")


def test_sevenscenes_registration_aligns_colour_with_depth(real):
    """Frames the model was not fitted on (it used 0:500:20): image edges meet depth edges far better."""
    uri = f"7scenes:{real / 'sevenscenes_redkitchen'}?frames=5:500:50&size=240x320&{FAST}"
    raw, reg = open_source(uri), open_source(uri + "&register=1")
    before = np.mean([edge_agreement(f.rgb, f.gt) for f in raw])
    after_frames = list(reg)
    after = np.mean([edge_agreement(f.rgb, f.gt) for f in after_frames])
    assert after > before + 0.07, (before, after)  # measured 0.316 → 0.427 on frames 5:500:25
    np.testing.assert_array_equal(after_frames[0].gt, raw[0].gt)  # the depth is untouched
    assert "warped into the depth camera" in after_frames[0].meta["note"]
    with pytest.raises(SourceError, match="register='maybe'.*expected 1"):
        open_source(uri + "&register=maybe")


def test_sevenscenes_register_rgb_model():
    """A vertical edge in the colour image lands where the fitted model puts it, parallax included."""
    from proxytta_edge.adapters.readers.sevenscenes import REGISTRATION, register_rgb

    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[:, 400:] = 255
    for z in (0.8, 3.0):
        out = register_rgb(rgb, np.full((480, 640), z, np.float32))
        r, cx = REGISTRATION, 319.5
        expect = (400 - 0.5 - cx - r["dx"] - r["parallax_px_m"] / z) / r["scale"] + cx  # where the blend is 50 %
        row = out[240, :, 0].astype(np.float32)
        crossing = np.flatnonzero(row >= 128)[0]
        assert abs(crossing - expect) <= 1.0, (z, crossing, expect)


def test_graspnet(real):
    src = open_source(f"graspnet:{real / 'realsense_d435'}?{FAST}")
    assert len(src) == 1
    f = src[0]
    assert f.rgb.shape == (720, 1280, 3)
    np.testing.assert_allclose(f.K[[0, 1, 0, 1], [0, 1, 2, 2]], [631.54864502, 631.20751953, 638.43517329,
                                                                 366.49904066])
    v = _valid(f.gt)
    assert 0.2 < v.min() < 0.3 and 1.5 < v.max() < 1.7 and 0.85 < v.size / f.gt.size < 0.92


def test_graspnet_scene_layout(real, tmp_path):
    import scipy.io

    cam = tmp_path / "scene_0000" / "realsense"
    for sub in ("rgb", "depth", "meta"):
        (cam / sub).mkdir(parents=True)
    for n in (0, 1):
        shutil.copy(real / "realsense_d435" / "color.png", cam / "rgb" / f"{n:04d}.png")
        shutil.copy(real / "realsense_d435" / "depth.png", cam / "depth" / f"{n:04d}.png")
        K = np.array([[600.0 + n, 0, 640], [0, 600, 360], [0, 0, 1]])
        scipy.io.savemat(cam / "meta" / f"{n:04d}.mat", {"intrinsic_matrix": K, "factor_depth": np.array([[500.0]])})
    src = open_source(f"graspnet:{cam}?{FAST}")
    assert len(src) == 2 and src[1].K[0, 0] == 601.0
    assert _valid(src[0].gt).max() == pytest.approx(1590 / 500)  # factor_depth 500 units per metre
    (cam / "meta" / "0001.mat").write_bytes(b"MATLAB junk")
    with pytest.raises(SourceError, match="0001.mat' is corrupt"):
        src[1]


# ---------------------------------------------------------------- KITTI

def test_kitti_raw_projection(real):
    src = open_source(f"kitti-raw:{real / 'kitti_raw_2011_09_26'}")
    assert len(src) == 10
    np.testing.assert_allclose(src.K, [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
    for i in (0, 9):
        f = src[i]
        assert f.rgb.shape == (375, 1242, 3) and f.gt is None and f.t == pytest.approx(i / 10)
        v = _valid(f.sparse)
        assert 12_000 < v.size < 25_000  # ~16k of the ~114k points of a scan fall in the image
        assert 2.0 < v.min() < 4.0 and 60 < v.max() < 80
        rows = np.nonzero(f.sparse.any(axis=1))[0]
        assert rows.min() > 60 and rows.max() == 374  # nothing in the sky, the road reaches the bottom


def test_kitti_raw_holdout(real):
    base = open_source(f"kitti-raw:{real / 'kitti_raw_2011_09_26'}?frames=0:1")[0]
    held = open_source(f"kitti-raw:{real / 'kitti_raw_2011_09_26'}?frames=0:1&holdout=0.2&seed=3")[0]
    n = np.count_nonzero(base.sparse)
    assert np.count_nonzero(held.gt) == round(0.2 * n)
    assert not (held.gt.astype(bool) & held.sparse.astype(bool)).any()
    np.testing.assert_array_equal(held.gt + held.sparse, base.sparse)
    again = open_source(f"kitti-raw:{real / 'kitti_raw_2011_09_26'}?frames=0:1&holdout=0.2&seed=3")[0]
    np.testing.assert_array_equal(again.gt, held.gt)


def test_project_scan_geometry():
    P = np.array([[100.0, 0, 50, 0], [0, 100, 40, 0], [0, 0, 1, 0]])
    pts = np.array([[0, 0, 10, 0], [0, 0, 5, 0], [1, 0.5, 10, 0], [0, 0, -3, 0], [0, 0, 0.05, 0], [100, 0, 10, 0]],
                   np.float32)
    sp = project_scan(pts, P, 80, 100)
    assert sp[40, 50] == 5.0  # two points on one pixel: the nearest wins
    assert sp[45, 60] == 10.0  # u = 50 + 100·1/10, v = 40 + 100·0.5/10
    assert np.count_nonzero(sp) == 2  # behind, too near, and outside are dropped
    kept, gt = split_holdout(sp, 0.5, np.random.default_rng(0))
    assert np.count_nonzero(kept) == 1 and np.count_nonzero(gt) == 1


def test_kitti_raw_timestamps_and_missing_calib(real, tmp_path):
    drive = tmp_path / "2011_09_26_drive_0001_sync"
    for sub in ("image_02/data", "velodyne_points/data"):
        (drive / sub).mkdir(parents=True)
    for n in range(2):
        shutil.copy(real / "kitti_raw_2011_09_26" / "image_02" / "data" / f"{n:010d}.png", drive / "image_02" / "data")
        shutil.copy(real / "kitti_raw_2011_09_26" / "velodyne_points" / "data" / f"{n:010d}.bin",
                    drive / "velodyne_points" / "data")
    with pytest.raises(SourceError, match="calib_cam_to_cam.txt"):
        open_source(f"kitti-raw:{drive}")
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):  # in the date folder, as KITTI ships it
        shutil.copy(real / "kitti_raw_2011_09_26" / name, tmp_path)
    (drive / "image_02" / "timestamps.txt").write_text("2011-09-26 13:02:25.964389445\n"
                                                       "2011-09-26 13:02:26.074898441\n")
    src = open_source(f"kitti-raw:{drive}")
    assert src[1].t - src[0].t == pytest.approx(0.110509, abs=1e-5)
    assert src[0].t == pytest.approx(1317042145.964389, abs=1e-5)
    bin1 = drive / "velodyne_points" / "data" / "0000000001.bin"
    bin1.write_bytes(bin1.read_bytes()[:-7])
    with pytest.raises(SourceError, match="0000000001.bin.*truncated"):
        src[1]


def test_kitti_dc_groundtruth_folder(real):
    src = open_source(f"kitti-dc:{real / 'kitti_dc_groundtruth'}")
    assert len(src) == 3
    assert src.default_sparse == "lines:64" and not src.native_sparse
    assert [f.t for f in src] == [0.5, 5.0, 10.0]  # frames 5, 50, 100 of the drive at 10 Hz
    for f in src:
        assert f.rgb.shape == (375, 1242, 3)
        np.testing.assert_allclose(f.K, [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
        assert "2011_09_26" in f.meta["K_note"]
        valid = f.gt > 0
        assert 0.18 <= valid.mean() <= 0.21
        assert np.nonzero(valid.any(axis=1))[0].min() >= 119
        v = f.gt[valid]
        assert 5.0 < v.min() < 5.5 and 80 < v.max() < 85
        s = f.sparse > 0
        assert 2_000 < s.sum() < 15_000 and np.all(f.sparse[s] == f.gt[s])
    q = open_source(f"kitti-dc:{real / 'kitti_dc_groundtruth'}?fx=707.0493&fy=707.0493&cx=604.0814&cy=180.5066")[0]
    assert q.K[0, 0] == 707.0493


def _write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def test_kitti_dc_velodyne_raw_layout(real, tmp_path):
    rng = np.random.default_rng(0)
    drive = tmp_path / "2011_09_26_drive_0001_sync"
    gts, sps = {}, {}
    for n in (5, 6):
        name = f"{n:010d}.png"
        _write_png(drive / "image_02" / "data" / name, rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
        sp = np.where(rng.random((40, 60)) < 0.05, rng.integers(256, 80 * 256, (40, 60)), 0).astype(np.uint16)
        gt = np.where(rng.random((40, 60)) < 0.3, rng.integers(256, 80 * 256, (40, 60)), 0).astype(np.uint16)
        _write_png(drive / "proj_depth" / "velodyne_raw" / "image_02" / name, sp)
        _write_png(drive / "proj_depth" / "groundtruth" / "image_02" / name, gt)
        sps[n], gts[n] = sp, gt
    _write_png(drive / "image_02" / "data" / "0000000004.png", np.zeros((40, 60, 3), np.uint8))  # no depth: left out
    shutil.copy(real / "kitti_raw_2011_09_26" / "calib_cam_to_cam.txt", tmp_path)
    src = open_source(f"kitti-dc:{drive}")
    assert len(src) == 2 and src.native_sparse
    for i, n in enumerate((5, 6)):
        f = src[i]
        np.testing.assert_array_equal(f.sparse, sps[n].astype(np.float32) / 256)
        np.testing.assert_array_equal(f.gt, gts[n].astype(np.float32) / 256)
        assert f.K[0, 0] == 721.5377 and "calib_cam_to_cam" in f.meta["K_note"]


def test_kitti_dc_selection_layout(tmp_path):
    stem = "2011_09_26_drive_0002_sync_{}_0000000005_image_02"
    _write_png(tmp_path / "image" / (stem.format("image") + ".png"), np.full((20, 30, 3), 9, np.uint8))
    sp = np.zeros((20, 30), np.uint16)
    sp[3, 4] = 2560
    _write_png(tmp_path / "velodyne_raw" / (stem.format("velodyne_raw") + ".png"), sp)
    (tmp_path / "intrinsics").mkdir()
    (tmp_path / "intrinsics" / (stem.format("image") + ".txt")).write_text("700 0 15 0 701 10 0 0 1\n")
    f = open_source(f"kitti-dc:{tmp_path}")[0]
    assert f.sparse[3, 4] == 10.0 and np.count_nonzero(f.sparse) == 1 and f.gt is None and f.t == 0.5
    assert f.K[1, 1] == 701 and f.K[0, 2] == 15


# ---------------------------------------------------------------- VOID

def test_void_layout_and_lists(tmp_path):
    rng = np.random.default_rng(1)
    names = ["1552097915.2062.png", "1552097915.21.png", "1552097915.3.png"]  # numeric, not lexicographic, order
    truth = {}
    for k, name in enumerate(names):
        _write_png(tmp_path / "image" / name, np.full((24, 32, 3), 10 * k, np.uint8))
        sp = np.where(rng.random((24, 32)) < 0.2, rng.integers(1, 5 * 256, (24, 32)), 0).astype(np.uint16)
        valid = np.where(rng.random((24, 32)) < 0.5, 255, 0).astype(np.uint8)
        gt = rng.integers(0, 6 * 256, (24, 32)).astype(np.uint16)
        _write_png(tmp_path / "sparse_depth" / name, sp)
        _write_png(tmp_path / "validity_map" / name, valid)
        _write_png(tmp_path / "ground_truth" / name, gt)
        truth[name] = (np.where(valid > 0, sp, 0).astype(np.float32) / 256, gt.astype(np.float32) / 256)
    with pytest.raises(SourceError, match="K.txt"):
        open_source(f"void:{tmp_path}")
    (tmp_path / "K.txt").write_text("5.1e2 0 16\n0 5.2e2 12\n0 0 1\n")
    src = open_source(f"void:{tmp_path}")
    assert len(src) == 3 and src.native_sparse
    assert [src[i].t for i in range(3)] == [1552097915.2062, 1552097915.21, 1552097915.3]
    for f, name in zip(src, names):
        np.testing.assert_array_equal(f.sparse, truth[name][0])
        np.testing.assert_array_equal(f.gt, truth[name][1])
        assert f.K[0, 0] == 510 and f.K[1, 1] == 520
    order = names[::-1]  # lists define the order
    for kind in ("image", "sparse_depth", "validity_map", "ground_truth"):
        (tmp_path / f"{kind}_list.txt").write_text("".join(f"{kind}/{n}\n" for n in order))
    listed = open_source(f"void:{tmp_path}")
    assert [f.meta["image_file"] for f in listed] == order
    np.testing.assert_array_equal(listed[0].sparse, truth[order[0]][0])


# ---------------------------------------------------------------- base query keys and errors

def test_base_query_keys(real):
    src = open_source(f"kitti-raw:{real / 'kitti_raw_2011_09_26'}?frames=2:8:3&size=188x620")
    assert len(src) == 2 and [f.meta["image_file"] for f in src] == ["0000000002.png", "0000000005.png"]
    f = src[0]
    assert f.rgb.shape == (188, 620, 3) and f.sparse.dtype == np.float32
    crop_w = round(375 * 620 / 188)  # centre crop to the aspect ratio, then resize
    assert f.K[0, 0] == pytest.approx(721.5377 * 620 / crop_w, rel=1e-9)
    assert f.K[0, 2] == pytest.approx((609.5593 - (1242 - crop_w) // 2 + 0.5) * 620 / crop_w - 0.5, rel=1e-9)
    info = src.info()
    assert (info["frames"], info["height"], info["width"]) == (2, 188, 620)


def test_damaged_and_missing_files(real, tmp_path):
    seq = tmp_path / "fr1_copy"
    shutil.copytree(real / "tum_fr1_desk", seq)
    depth = seq / "depth" / "1305031453.374112.png"
    depth.write_bytes(depth.read_bytes()[:5000])
    src = open_source(f"tum:{seq}?{FAST}")
    with pytest.raises(SourceError, match="1305031453.374112.png' is truncated"):
        src[0]
    rgb = seq / "rgb" / "1305031453.391690.png"
    data = bytearray(rgb.read_bytes())
    data[500:520] = bytes(20)
    rgb.write_bytes(bytes(data))
    with pytest.raises(SourceError, match="1305031453.391690.png' is truncated or corrupt: CRC error"):
        src[1]
    (seq / "rgb.txt").unlink()
    with pytest.raises(SourceError, match="missing TUM list file .*rgb.txt"):
        open_source(f"tum:{seq}")
    empty = tmp_path / "empty"
    empty.mkdir()
    for scheme in ("nyu", "void", "graspnet", "kitti-dc", "kitti-raw", "7scenes", "folder"):
        with pytest.raises(SourceError) as exc:
            len(open_source(f"{scheme}:{empty}"))
        assert "\n" not in str(exc.value) and str(empty) in str(exc.value)
    with pytest.raises(SourceError, match="does not exist"):
        open_source(f"nyu:{tmp_path / 'nowhere'}")
    with pytest.raises(SourceError, match="unknown query parameter.*camara"):
        open_source(f"tum:{real / 'tum_fr1_desk'}?camara=fr1")
