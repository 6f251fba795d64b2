"""`?corrupt=NAME:SEVERITY` on real frames: every family shifts the image (more at higher severity), the same way
on every read, the sparse input stays the clean frame's unless `corrupt_sparse=1`, bad specs are one-line errors."""
import numpy as np
import pytest

from proxytta_edge.adapters import open_source
from proxytta_edge.adapters.corruptions import CORRUPTIONS, SENSOR_SHIFTS, Corruption, parse_list
from proxytta_edge.adapters.errors import KitError
from proxytta_edge.adapters.sparse import make_sampler


def _tum(real_data, query=""):
    return f"tum:{real_data / 'tum_fr1_desk'}?frames=0:2&size=120x160&sparse=uniform:0.02{query}"


def test_all_families_shift_a_real_frame_more_with_severity(real_data):
    clean = open_source(_tum(real_data))[1]
    assert len(CORRUPTIONS) == 18 + len(SENSOR_SHIFTS) - 1  # motion_blur is both
    for name in CORRUPTIONS:
        diffs = []
        for sev in (1, 5):
            f = open_source(_tum(real_data, f"&corrupt={name}:{sev}"))[1]
            assert f.rgb.dtype == np.uint8 and f.rgb.shape == clean.rgb.shape, name
            np.testing.assert_array_equal(f.sparse, clean.sparse)  # a separate depth sensor: untouched
            np.testing.assert_array_equal(f.gt, clean.gt)
            np.testing.assert_array_equal(f.K, clean.K)
            assert f.meta["corrupt"] == f"{name}:{sev}"
            diffs.append(np.abs(f.rgb.astype(np.float64) - clean.rgb).mean())
        assert diffs[0] > 0.5, (name, diffs)
        assert diffs[1] > diffs[0], (name, diffs)


def test_corruption_is_deterministic_per_frame_and_trial(real_data):
    uri = _tum(real_data, "&corrupt=gaussian_noise:3")
    a, b = open_source(uri)[0], open_source(uri)[0]
    np.testing.assert_array_equal(a.rgb, b.rgb)
    other_frame = open_source(uri)[1]
    other_trial = open_source(uri, trial=1)[0]
    clean = open_source(_tum(real_data))
    noise0 = a.rgb.astype(int) - clean[0].rgb
    assert not np.array_equal(noise0, other_frame.rgb.astype(int) - clean[1].rgb)
    assert not np.array_equal(a.rgb, other_trial.rgb)


def test_corrupt_sparse_resamples_harris_on_the_corrupted_image(real_data):
    base = f"tum:{real_data / 'tum_fr1_desk'}?frames=0:1&size=120x160&sparse=harris:96"
    clean = open_source(base)[0]
    kept = open_source(base + "&corrupt=motion_blur:5")[0]
    resampled = open_source(base + "&corrupt=motion_blur:5&corrupt_sparse=1")[0]
    np.testing.assert_array_equal(kept.sparse, clean.sparse)
    np.testing.assert_array_equal(resampled.rgb, kept.rgb)
    # the very sampler and rng of the clean frame, run on the corrupted image
    expected = make_sampler("harris:96")(clean.gt, kept.rgb, np.random.default_rng([0, 0, clean.index]))
    np.testing.assert_array_equal(resampled.sparse, expected)
    assert not np.array_equal(resampled.sparse > 0, clean.sparse > 0)
    assert resampled.meta["corrupt_sparse"] is True


@pytest.mark.parametrize("query, message", [
    ("&corrupt=sunburn:3", "unknown corruption 'sunburn'"),
    ("&corrupt=fog:6", "severity 1-5"),
    ("&corrupt=fog", "NAME:SEVERITY"),
    ("&corrupt=fog:3&corrupt_sparse=yes", "corrupt_sparse must be 0 or 1"),
    ("&corrupt_sparse=1", "corrupt_sparse needs corrupt"),
])
def test_bad_corruption_queries_are_one_line_errors(real_data, query, message):
    with pytest.raises(KitError, match=message) as exc:
        open_source(_tum(real_data, query))
    assert "\n" not in str(exc.value)


def test_corrupt_sparse_refused_where_the_sparse_input_is_a_sensors(real_data):
    uri = f"kitti-raw:{real_data / 'kitti_raw_2011_09_26'}?frames=0:1&corrupt=fog:2&corrupt_sparse=1"
    with pytest.raises(KitError, match="keeps its own sparse input"):
        open_source(uri)
    f = open_source(uri.replace("&corrupt_sparse=1", ""))[0]  # the lidar's points stay as they were
    assert f.meta["corrupt"] == "fog:2" and (f.sparse > 0).sum() > 1000


def test_parse_list_and_aliases():
    assert [str(c) for c in parse_list("dark:3, jpeg_compression:2,elastic:1")] == \
        ["dark:3", "jpeg:2", "elastic_transform:1"]
    assert Corruption.parse("FOG:4") == Corruption("fog", 4)
    with pytest.raises(ValueError):
        parse_list(" , ")


def _edges_x(gray: np.ndarray) -> np.ndarray:
    return np.abs(np.diff(gray.astype(np.float64), axis=1))


def test_sensor_shifts_are_one_setting_a_stream_and_do_what_they_say(real_data):
    """A camera's shift is the same on every frame (no per-frame draw), and each moves the image the way its
    name says: colour balance changes the channel ratios, gamma darkens, geometry moves edges, low_res blurs."""
    frames = [open_source(_tum(real_data))[i] for i in (0, 1)]
    rgb = frames[1].rgb.astype(np.float64)
    out = {}
    for name in SENSOR_SHIFTS:
        c = Corruption.parse(f"{name}:4")
        a = c.apply(frames[1].rgb, c.rng(0, 0, 1)).astype(np.float64)
        if name != "motion_blur":  # the RoboDepth family draws its direction per frame
            np.testing.assert_array_equal(a, c.apply(frames[1].rgb, c.rng(0, 0, 7)))
        out[name] = a
    ratio = lambda x: x[..., 0].mean() / max(x[..., 2].mean(), 1e-6)  # noqa: E731
    assert ratio(out["white_balance"]) > 1.2 * ratio(rgb)
    assert abs(out["color_response"].mean() - rgb.mean()) < 0.25 * rgb.mean()  # colours, not exposure
    assert np.abs(out["color_response"] - rgb).mean() > 3
    assert out["gamma"].mean() < 0.8 * rgb.mean()
    assert _edges_x(out["low_res"].mean(2)).mean() < 0.8 * _edges_x(rgb.mean(2)).mean()
    # misregistration: the content moved right by the severity's 12 px and down by 6 (at 120 rows: 6 and 3)
    shifted = out["misregistration"]
    h, w = rgb.shape[:2]
    errs = {(dx, dy): np.abs(shifted[20 + dy:h - 20 + dy, 20 + dx:w - 20 + dx] - rgb[20:h - 20, 20:w - 20]).mean()
            for dx in range(0, 10) for dy in range(0, 6)}
    assert min(errs, key=errs.get) == (6, 3), errs
    # rolling shutter: no shift on the middle row, opposite shifts at the top and the bottom
    rs = out["rolling_shutter"]
    mid = rs.shape[0] // 2
    np.testing.assert_allclose(rs[mid, 10:-10], rgb[mid, 10:-10], atol=2)
    assert np.abs(rs[5] - rgb[5]).mean() > 2 and np.abs(rs[-6] - rgb[-6]).mean() > 2
    # fov: the centre stays, the borders move
    fv = out["fov"]
    c = np.array(fv.shape[:2]) // 2
    assert np.abs(fv[c[0] - 2:c[0] + 2, c[1] - 2:c[1] + 2] - rgb[c[0] - 2:c[0] + 2, c[1] - 2:c[1] + 2]).mean() < \
        np.abs(fv[:10, :10] - rgb[:10, :10]).mean()
