"""Synthetic indoor source: determinism, random access, depth and K sanity, RGB-only shifts, the source URI."""
from __future__ import annotations

import time

import numpy as np
import pytest

from proxytta_edge.adapters.frame import Frame, scale_intrinsics
from proxytta_edge.adapters.source import SourceError, open_source
from proxytta_edge.adapters.sparse import density
from proxytta_edge.adapters.synthetic import SCENE_LEN, SHIFTS, make_scene, render_frame

H, W = 60, 80


def test_deterministic_per_seed() -> None:
    a = render_frame(0, 7, H, W)
    b = render_frame(0, 7, H, W)
    c = render_frame(1, 7, H, W)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0]) and not np.array_equal(a[1], c[1])
    # noisy shifts draw their noise from (seed, index) too
    np.testing.assert_array_equal(render_frame(0, 7, H, W, "noise")[0], render_frame(0, 7, H, W, "noise")[0])


def test_random_access_equals_sequential() -> None:
    uri = f"synthetic:indoor?frames={SCENE_LEN - 2}:{SCENE_LEN + 2}&size={H}x{W}&seed=4&sparse=uniform:0.01"
    seq = list(open_source(uri))  # crosses the boundary between two rooms
    assert [f.index for f in seq] == list(range(SCENE_LEN - 2, SCENE_LEN + 2))
    fresh = open_source(uri)
    for k in (3, 0, 2):  # out of order, on a fresh source
        f = fresh[k]
        np.testing.assert_array_equal(f.rgb, seq[k].rgb)
        np.testing.assert_array_equal(f.gt, seq[k].gt)
        np.testing.assert_array_equal(f.sparse, seq[k].sparse)
        rgb, depth, K = render_frame(4, f.index, H, W)
        np.testing.assert_array_equal(rgb, f.rgb)
        np.testing.assert_array_equal(depth, f.gt)
    assert [f.meta["scene"] for f in seq] == [0, 0, 1, 1]


@pytest.mark.parametrize("seed", [0, 9])
def test_depth_range_and_validity(seed: int) -> None:
    for index in range(0, 6 * SCENE_LEN, 37):
        _, depth, _ = render_frame(seed, index, H, W)
        assert depth.dtype == np.float32
        valid = depth > 0
        assert valid.mean() > 0.99
        assert 0.3 <= depth[valid].min() and depth.max() <= 9.0, (index, depth[valid].min(), depth.max())
        assert 0.8 < np.median(depth[valid]) < 6.5


def test_intrinsics_consistent_with_size_and_geometry() -> None:
    rgb2, depth2, K2 = render_frame(2, 30, 2 * H, 2 * W)
    rgb1, depth1, K1 = render_frame(2, 30, H, W)
    assert rgb1.shape == (H, W, 3) and depth1.shape == (H, W) and K1.dtype == np.float64
    assert K1[0, 0] == K1[1, 1] and K1[0, 2] == (W - 1) / 2 and K1[1, 2] == (H - 1) / 2
    fov = np.degrees(2 * np.arctan(W / 2 / K1[0, 0]))
    assert 55 <= fov <= 70
    np.testing.assert_allclose(K1, scale_intrinsics(K2, 0.5, 0.5), atol=1e-9)
    # back-projected with K and the pose, every pixel lands on or inside the room box
    src = open_source(f"synthetic:indoor?frames=40&size={H}x{W}&seed=2&sparse=uniform:0.01")
    f = src[30]
    np.testing.assert_array_equal(f.gt, depth1)
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - K1[0, 2]) / K1[0, 0], (v - K1[1, 2]) / K1[1, 1], np.ones_like(u, float)], -1)
    cam = rays * depth1[..., None]
    pose = np.array(f.meta["pose"])
    world = cam.reshape(-1, 3) @ pose[:3, :3].T + pose[:3, 3]
    dims = make_scene(2, 0).dims
    assert (world > -1e-3).all() and (world < dims + 1e-3).all()
    on_shell = (np.abs(world) < 1e-2) | (np.abs(world - dims) < 1e-2)
    assert on_shell.any(axis=1).mean() > 0.3  # walls, floor and ceiling are a good part of the view


@pytest.mark.parametrize("shift", [s for s in SHIFTS if s != "none"])
def test_shift_changes_rgb_only(shift: str) -> None:
    rgb0, depth0, K0 = render_frame(5, 12, H, W)
    rgb, depth, K = render_frame(5, 12, H, W, shift, 0.6)
    np.testing.assert_array_equal(depth, depth0)
    np.testing.assert_array_equal(K, K0)
    diff = np.abs(rgb.astype(np.int16) - rgb0).mean()
    assert diff > 3.0, f"{shift}: mean RGB change only {diff:.2f}"
    weaker = np.abs(render_frame(5, 12, H, W, shift, 0.2)[0].astype(np.int16) - rgb0).mean()
    assert weaker < diff  # strength is a dial


def test_fog_greys_far_pixels_more_than_near() -> None:
    rgb0, depth, _ = render_frame(6, 40, 120, 160)
    fog, _, _ = render_frame(6, 40, 120, 160, "fog", 0.8)
    air = 255 * 0.55 ** (1 / 2.2)  # the airlight in display values
    d0 = np.abs(rgb0.astype(np.float32) - air).mean(-1)
    d1 = np.abs(fog.astype(np.float32) - air).mean(-1)
    ok = d0 > 15  # pixels that were clearly not grey already
    near = ok & (depth < np.quantile(depth, 0.25))
    far = ok & (depth > np.quantile(depth, 0.75))
    left_near = (d1[near] / d0[near]).mean()  # share of the contrast to grey that survives the fog
    left_far = (d1[far] / d0[far]).mean()
    assert near.sum() > 100 and far.sum() > 100
    assert left_far < 0.8 * left_near, (left_near, left_far)


def test_open_source_yields_valid_frames_with_half_percent_sparse() -> None:
    src = open_source(f"synthetic:indoor?frames=5&size={H}x{W}")
    assert len(src) == 5
    frames = list(src)
    assert len(frames) == 5
    for i, f in enumerate(frames):
        assert isinstance(f, Frame) and (f.height, f.width) == (H, W) and f.gt is not None
        assert f.t == pytest.approx(i / 30) and f.index == i
        assert f.meta["scene"] == 0 and f.meta["shift"] == "none"
        assert 0.9 * 0.005 <= density(f.sparse) <= 0.005 + 1e-9  # harris by default, ~24 of 4800 pixels
        on = f.sparse > 0
        np.testing.assert_array_equal(f.sparse[on], f.gt[on])
    info = src.info()
    assert info["frames"] == 5 and (info["height"], info["width"]) == (H, W)


def test_default_size_count_and_shift_meta() -> None:
    src = open_source("synthetic:indoor?shift=fog&strength=0.5&sparse=uniform:0.01")
    assert len(src) == 200
    f = src[199]
    assert (f.height, f.width) == (240, 320)
    assert f.meta["shift"] == "fog" and f.meta["strength"] == 0.5 and f.meta["scene"] == 199 // SCENE_LEN


def test_camera_moves_smoothly_within_a_room() -> None:
    src = open_source(f"synthetic:indoor?frames={SCENE_LEN + 1}&size=30x40&sparse=uniform:0.01")
    frames = list(src)
    poses = [np.array(f.meta["pose"]) for f in frames[:SCENE_LEN]]
    steps = [np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(poses, poses[1:])]
    turns = [np.degrees(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1)))
             for a, b in zip(poses, poses[1:])]
    assert 0.002 < min(steps) and max(steps) < 0.1  # metres per frame at 30 frames/s
    assert max(turns) < 3.0  # degrees per frame
    assert max(np.linalg.norm(p[:3, 3] - poses[0][:3, 3]) for p in poses) > 0.3  # it does travel
    assert {f.meta["scene"] for f in frames[:SCENE_LEN]} == {0} and frames[SCENE_LEN].meta["scene"] == 1


@pytest.mark.parametrize("query", ["shift=rain", "strength=1.5", "frames=0", "frames=abc", "sparse=bogus"])
def test_bad_query_raises_source_error(query: str) -> None:
    with pytest.raises(SourceError, match=query.split("=")[1] if "strength" not in query else "strength"):
        open_source(f"synthetic:indoor?size={H}x{W}&{query}")


def test_unknown_scene_kind() -> None:
    with pytest.raises(SourceError, match="beach"):
        open_source("synthetic:beach")


def test_render_speed() -> None:
    render_frame(0, 0, 240, 320)
    t0 = time.perf_counter()
    for i in range(10):
        render_frame(0, 15 * i, 240, 320)
    fps = 10 / (time.perf_counter() - t0)
    assert fps > 8, f"{fps:.1f} frames/s at 240×320"  # ~35 here on one core; slack for a loaded CI box
