"""Scan → sparse depth: sensor points, extrinsics files, pinhole projection against hand-computed pixels."""
import json
import math

import numpy as np
import pytest

from proxytta_edge.adapters.projection import load_extrinsics, project_points, project_scan, scan_points
from proxytta_edge.adapters.source import SourceError

# The docstring's example: lidar 10 cm below the camera, scan plane level, 0° straight ahead.
T_BELOW = [[0, 1, 0, 0], [0, 0, 1, 0.10], [1, 0, 0, 0], [0, 0, 0, 1]]
K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
H, W = 80, 100


def test_scan_points_follow_the_planar_convention():
    pts = scan_points(np.array([0, math.pi / 2, 1.0]), np.array([2.0, 3.0, 0.0]))
    np.testing.assert_allclose(pts, [[2, 0, 0], [0, 3, 0]], atol=1e-12)  # the zero range is dropped


def test_projection_matches_hand_computed_pixels():
    T = np.array(T_BELOW, float)
    # sensor (2, 0, 0) → camera (0, 0.1, 2) → u = 50, v = 100·0.1/2 + 40 = 45
    # sensor (2, 0.5, 0) → camera (0.5, 0.1, 2) → u = 100·0.5/2 + 50 = 75, v = 45
    # sensor (-1, 0, 0) → camera z = −1: behind, dropped; sensor (1, 3, 0) → u = 350: outside, dropped
    angles = np.array([0.0, math.atan2(0.5, 2), math.pi, math.atan2(3, 1)])
    ranges = np.array([2.0, math.hypot(2, 0.5), 1.0, math.hypot(1, 3)])
    sparse = project_scan(angles, ranges, T, K, H, W)
    assert sparse.dtype == np.float32 and sparse.shape == (H, W)
    assert list(zip(*np.nonzero(sparse))) == [(45, 50), (45, 75)]
    np.testing.assert_allclose(sparse[45, [50, 75]], [2.0, 2.0], rtol=1e-6)  # z, not the range


def test_nearest_point_wins_and_pixel_centres_round():
    # On one camera ray: (0.5, 0, 2) and (1, 0, 4) both land on u = 75, v = 40; the nearer one stays.
    pts = np.array([[1.0, 0, 4], [0.5, 0, 2], [0.0, 0.0049, 1.0], [0.0, 0.0051, 1.0]])
    sparse = project_points(pts, K, H, W)
    assert sparse[40, 75] == pytest.approx(2.0)
    # v = 40.49 rounds to row 40, v = 40.51 to row 41 (pixel centres at integer coordinates)
    assert sparse[40, 50] == pytest.approx(1.0) and sparse[41, 50] == pytest.approx(1.0)
    assert np.count_nonzero(sparse) == 3


def test_extrinsics_from_json_and_text(tmp_path):
    j = tmp_path / "T.json"
    j.write_text(json.dumps({"T_cam_from_sensor": T_BELOW}))
    t = tmp_path / "T.txt"
    t.write_text("# T_cam_from_sensor\n0 1 0 0\n0, 0, 1, 0.10\n1 0 0 0\n0 0 0 1\n")
    np.testing.assert_array_equal(load_extrinsics(j), np.array(T_BELOW))
    np.testing.assert_array_equal(load_extrinsics(t), np.array(T_BELOW))


@pytest.mark.parametrize("content,message", [
    ({"T_cam_from_sensor": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "must be a rotation"),
    ({"T_cam_from_sensor": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]}, "det"),
    ({"T_cam_from_sensor": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]}, r"4×4 matrix, got shape \(3, 4\)"),
    ({"T_cam_from_sensor": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]}, "last row"),
    ({"T_cam_from_sensor": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 250], [0, 0, 0, 1]]}, "expected metres"),
    ({"T": []}, "field 'T_cam_from_sensor' missing"),
    ("1 0 0\n0 1 0\n0 0 1\n", "4 lines of 4 numbers"),
    ("a b c d\n", "4 lines of 4 numbers"),
])
def test_bad_extrinsics_are_refused_clearly(tmp_path, content, message):
    f = tmp_path / "bad.json"
    f.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(SourceError, match=message) as err:
        load_extrinsics(f)
    assert str(f) in str(err.value) and "\n" not in str(err.value)


def test_missing_extrinsics_file(tmp_path):
    with pytest.raises(SourceError, match="extrinsics file not found"):
        load_extrinsics(tmp_path / "nope.json")
