"""`proxytta data info|preview` through the real CLI entry point, on the real samples and on broken inputs."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from proxytta_edge.cli import main

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
FAST = "sparse=uniform:0.005"
KEYS = {"frames", "height", "width", "K", "depth_min_m", "depth_max_m", "sparse_density"}

# (uri relative to REAL, frames, height, width, fx, depth range the sample frames must fall in)
CASES = [
    (f"tum:tum_fr1_desk?{FAST}", 9, 480, 640, 517.3, (0.5, 3.0)),
    (f"nyu:nyu_v2/metric3d_nyu_demo?{FAST}", 3, 480, 640, 518.8579, (0.6, 8.5)),
    (f"nyu:nyu_v2/unidepth_demo?{FAST}", 1, 480, 640, 518.8579, (1.5, 10.0)),
    (f"7scenes:sevenscenes_redkitchen?{FAST}", 500, 480, 640, 585.0, (0.5, 4.5)),
    ("kitti-raw:kitti_raw_2011_09_26", 10, 375, 1242, 721.5377, (2.0, 80.0)),
    ("kitti-dc:kitti_dc_groundtruth", 3, 375, 1242, 721.5377, (5.0, 85.0)),
    (f"graspnet:realsense_d435?{FAST}", 1, 720, 1280, 631.54864502, (0.2, 1.6)),
]


@pytest.fixture
def real() -> Path:
    if not REAL.is_dir():
        pytest.skip(f"real samples folder {REAL} absent")
    return REAL


def _uri(real: Path, rel: str) -> str:
    scheme, rest = rel.split(":", 1)
    return f"{scheme}:{real / rest}"


@pytest.mark.parametrize("rel,frames,height,width,fx,depth", CASES, ids=[c[0].split("?")[0] for c in CASES])
def test_info_json(real, capsys, rel, frames, height, width, fx, depth):
    assert main(["data", "info", _uri(real, rel), "--json", "--sample", "3"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    s = json.loads(out[-1])
    assert KEYS <= set(s)
    assert (s["frames"], s["height"], s["width"]) == (frames, height, width)
    assert s["K"][0][0] == pytest.approx(fx, rel=1e-6) and s["fx"] == s["K"][0][0]
    assert depth[0] <= s["depth_min_m"] < s["depth_max_m"] <= depth[1] + 1e-3
    assert s["frames_sampled"] == min(3, frames)
    # uniform:0.005 takes 0.5 % of the valid pixels (65–90 % valid indoors); lidar is denser
    expected_density = {"kitti-raw": (0.02, 0.05), "kitti-dc": (0.005, 0.05)}.get(rel.split(":")[0], (0.003, 0.005))
    assert expected_density[0] < s["sparse_density"] < expected_density[1]
    assert any(line.startswith("resolution") and f"{width}×{height}" in line for line in out)


def test_info_text_says_how_many_frames_were_read(real, capsys):
    assert main(["data", "info", _uri(real, f"7scenes:sevenscenes_redkitchen?{FAST}"), "--sample", "2"]) == 0
    out = capsys.readouterr().out
    assert "over 2 of 500 frames" in out and "fx=585.0000" in out


def test_preview_writes_a_contact_sheet(real, tmp_path, capsys):
    out = tmp_path / "sheet" / "tum.png"
    assert main(["data", "preview", _uri(real, f"tum:tum_fr1_desk?{FAST}"), "--out", str(out), "--frames", "2"]) == 0
    img = cv2.imread(str(out), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[1] == 3 * 400  # rgb | sparse | gt
    assert img.shape[0] == 2 * 300 + 24  # two rows of 400×300 panels and a footer
    gt_panel = img[:300, 800:]
    assert (gt_panel.sum(axis=2) > 0).mean() > 0.7  # the dense gt is colour-mapped
    assert "wrote" in capsys.readouterr().out
    kitti = tmp_path / "kitti.png"
    assert main(["data", "preview", _uri(real, "kitti-raw:kitti_raw_2011_09_26"), "--out", str(kitti)]) == 0
    sheet = cv2.imread(str(kitti))
    assert sheet.shape[0] == 4 * round(375 * 400 / 1242) + 24
    sparse_panel = sheet[: round(375 * 400 / 1242), 400:800]
    assert 0.05 < (sparse_panel.sum(axis=2) > 0).mean() < 0.8  # dilated lidar points, not a dense map


def _one_error_line(capfd) -> str:
    captured = capfd.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1, captured.err
    assert "Traceback" not in captured.err and err[0].startswith("proxytta data: error: ")
    return err[0]


def test_errors_are_one_line(real, tmp_path, capfd):
    seq = tmp_path / "fr1"
    shutil.copytree(real / "tum_fr1_desk", seq)
    depth = seq / "depth" / "1305031453.374112.png"
    depth.write_bytes(depth.read_bytes()[:3000])
    assert main(["data", "info", f"tum:{seq}?{FAST}"]) == 1
    assert "1305031453.374112.png' is truncated" in _one_error_line(capfd)

    rgb = seq / "rgb" / "1305031453.359684.png"
    rgb.write_bytes(b"not a png at all" * 10)
    assert main(["data", "preview", f"tum:{seq}?{FAST}", "--out", str(tmp_path / "x.png")]) == 1
    assert "1305031453.359684.png' is corrupt" in _one_error_line(capfd)

    (seq / "depth.txt").unlink()
    assert main(["data", "info", f"tum:{seq}"]) == 1
    assert "missing TUM list file" in _one_error_line(capfd)

    empty = tmp_path / "empty"
    empty.mkdir()
    for uri, why in [(f"void:{empty}", "K.txt"), (f"nyu:{empty}", "no NYU frames"),
                     (f"kitti-dc:{empty}", "not a KITTI depth-completion folder"),
                     (f"folder:{empty}", "missing recording.json"), (f"tum:{tmp_path / 'gone'}", "does not exist"),
                     (f"tumm:{seq}", "unknown scheme 'tumm'"), ("no-scheme-here", "not a source URI")]:
        assert main(["data", "info", uri]) == 1
        assert why in _one_error_line(capfd)


def test_info_on_a_recording(tmp_path, capsys):
    from proxytta_edge.adapters import Frame
    from proxytta_edge.adapters.recording import RecordingWriter

    rng = np.random.default_rng(0)
    with RecordingWriter(tmp_path, sensor_meta={"camera": "x"}) as w:
        for i in range(3):
            sparse = np.zeros((20, 30), np.float32)
            sparse[5, 5:10] = 2.0 + i
            w.write(Frame(rng.integers(0, 256, (20, 30, 3), dtype=np.uint8), sparse, None,
                          np.array([[25.0, 0, 15], [0, 25, 10], [0, 0, 1]]), t=i, index=i))
    assert main(["data", "info", f"folder:{tmp_path}", "--json"]) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (s["frames"], s["height"], s["width"], s["depth_of"]) == (3, 20, 30, "sparse")
    assert s["depth_min_m"] == pytest.approx(2.0) and s["depth_max_m"] == pytest.approx(4.0)
    assert s["sparse_density"] == pytest.approx(5 / 600)
