"""Sparse samplers: counts, exact copied values, determinism, line structure, outlier filter, spec errors."""
from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from proxytta_edge.adapters.sparse import density, make_sampler, remove_outliers


def _scene(h: int = 120, w: int = 160, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A blocky textured image (many corners) and a dense depth with an invalid band and holes."""
    rng = np.random.default_rng(seed)
    blocks = (rng.random((h // 8, w // 8, 3)) * 255).astype(np.uint8)
    rgb = cv2.resize(blocks, (w, h), interpolation=cv2.INTER_NEAREST)
    depth = (0.5 + 4.5 * rng.random((h, w))).astype(np.float32)
    depth[: h // 10] = 0  # invalid band at the top
    depth[rng.random((h, w)) < 0.05] = 0  # scattered holes
    return rgb, depth


def _check_copied(sparse: np.ndarray, dense: np.ndarray) -> None:
    assert sparse.dtype == np.float32 and sparse.shape == dense.shape
    on = sparse > 0
    assert (dense[on] > 0).all(), "a point landed on an invalid pixel"
    np.testing.assert_array_equal(sparse[on], dense[on])


@pytest.mark.parametrize("n", [100, 300])
def test_harris_count_and_exact_values(n: int) -> None:
    rgb, depth = _scene()
    out = make_sampler(f"harris:{n}")(depth, rgb, np.random.default_rng(0))
    k = int(np.count_nonzero(out))
    assert 0.9 * n <= k <= n
    _check_copied(out, depth)


def test_harris_default_count_is_half_a_percent() -> None:
    rgb, depth = _scene()
    out = make_sampler("harris")(depth, rgb, np.random.default_rng(1))
    assert 0.9 * 0.005 <= density(out) <= 0.005 + 1e-9


def test_harris_flat_image_falls_back_to_valid_pixels() -> None:
    _, depth = _scene()
    flat = np.full(depth.shape + (3,), 128, np.uint8)  # no corners at all
    out = make_sampler("harris:80")(depth, flat, np.random.default_rng(0))
    assert 72 <= np.count_nonzero(out) <= 80
    _check_copied(out, depth)


def test_harris_deterministic_per_seed() -> None:
    rgb, depth = _scene()
    s = make_sampler("harris:200")
    a = s(depth, rgb, np.random.default_rng(5))
    b = s(depth, rgb, np.random.default_rng(5))
    c = s(depth, rgb, np.random.default_rng(6))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a > 0, c > 0)


def test_harris_picks_corners() -> None:
    """On a grid of bright squares (280 corners) the 40 picked points sit on square corners, not edges or flats."""
    h, w = 120, 160
    rgb = np.zeros((h, w, 3), np.uint8)
    corners = []
    for top in range(8, h - 8, 16):
        for left in range(8, w - 8, 16):
            rgb[top:top + 8, left:left + 8] = 255
            corners += [(top, left), (top, left + 7), (top + 7, left), (top + 7, left + 7)]
    depth = np.full((h, w), 2.0, np.float32)
    out = make_sampler("harris:40")(depth, rgb, np.random.default_rng(0))
    v, u = np.nonzero(out)
    dist = np.sqrt(((np.stack([v, u], 1)[:, None] - np.array(corners)[None]) ** 2).sum(-1)).min(1)
    assert 36 <= len(v) <= 40
    assert (dist <= 2).mean() >= 0.9, np.round(dist, 1)
    # and they spread over the grid rather than piling up in one place
    assert np.ptp(v) > 0.6 * h and np.ptp(u) > 0.6 * w


def test_harris_fast_at_vga() -> None:
    rgb, depth = _scene(480, 640)
    s = make_sampler("harris")
    s(depth, rgb, np.random.default_rng(0))  # warm-up (imports)
    t0 = time.perf_counter()
    out = s(depth, rgb, np.random.default_rng(1))
    dt = time.perf_counter() - t0
    assert np.count_nonzero(out) >= 0.9 * round(0.005 * 480 * 640)
    assert dt < 0.6, f"harris at 480×640 took {dt * 1000:.0f} ms"  # ~100 ms on one core; slack for CI


def test_uniform_fraction() -> None:
    rgb, depth = _scene()
    out = make_sampler("uniform:0.02")(depth, rgb, np.random.default_rng(0))
    n_valid = int((depth > 0).sum())
    assert abs(np.count_nonzero(out) - 0.02 * n_valid) <= 1
    _check_copied(out, depth)
    again = make_sampler("uniform:0.02")(depth, rgb, np.random.default_rng(0))
    np.testing.assert_array_equal(out, again)


def test_lines_concentrated_on_few_rows() -> None:
    rgb, depth = _scene()
    out = make_sampler("lines:16")(depth, rgb, np.random.default_rng(0))
    rows = np.flatnonzero((out > 0).any(axis=1))
    valid_rows = np.flatnonzero((depth > 0).any(axis=1))
    assert len(rows) <= 16 and len(rows) >= 12  # the top rows are invalid, so a couple of beams see nothing
    assert set(rows) <= set(valid_rows)
    _check_copied(out, depth)
    # along a line every STEP-th column is kept: spacing = round(0.4 * 120 / 16) = 3
    cols = np.flatnonzero(out[rows[len(rows) // 2]] > 0)
    assert np.all(np.diff(cols) % 3 == 0)
    assert 40 <= len(cols) <= 54  # ~53 columns, minus the 5 % holes
    # lines:BEAMS:STEP overrides the step; a different seed moves the beams
    dense_rows = make_sampler("lines:16:1")(depth, rgb, np.random.default_rng(0))
    assert np.count_nonzero(dense_rows) > 2.5 * np.count_nonzero(out)
    other = make_sampler("lines:16")(depth, rgb, np.random.default_rng(1))
    assert not np.array_equal(out > 0, other > 0)


def test_remove_outliers_hand_built() -> None:
    s = np.zeros((20, 20), np.float32)
    s[5, 5] = 1.0  # near foreground point
    s[5, 7] = 3.0  # background seen through it, 2 m further, within 7×7: outlier
    s[6, 4] = 2.0  # 1.0 m further than its neighbour: kept
    s[15, 15] = 9.0  # isolated point: kept
    s[0, 0] = 4.0  # corner point at the border, far from everything: kept
    keep = remove_outliers(s)
    assert keep.dtype == bool
    assert keep[5, 5] and keep[6, 4] and keep[15, 15] and keep[0, 0]
    assert not keep[5, 7]
    assert keep.sum() == 4  # nothing invented at empty pixels
    # a point 4 pixels away lies outside the 7×7 window, so it stays
    s2 = np.zeros((20, 20), np.float32)
    s2[5, 5], s2[5, 9] = 1.0, 5.0
    assert remove_outliers(s2)[5, 9]
    assert not remove_outliers(s2, kernel=9)[5, 9]


def test_density() -> None:
    s = np.zeros((10, 10), np.float32)
    s[0, :5] = 1.0
    assert density(s) == pytest.approx(0.05)


@pytest.mark.parametrize("spec", ["harris:0", "harris:abc", "uniform:2", "uniform:x", "lines:", "lines:0",
                                  "bogus", "lines:4:2:1"])
def test_bad_spec_raises_naming_it(spec: str) -> None:
    with pytest.raises(ValueError, match=spec.split(":")[0]):
        make_sampler(spec)
    with pytest.raises(ValueError) as exc:
        make_sampler(spec)
    assert spec in str(exc.value)


@pytest.mark.parametrize("spec", ["native", "keep"])
def test_native_is_not_a_sampler(spec: str) -> None:
    with pytest.raises(ValueError, match="not a sampler"):
        make_sampler(spec)
