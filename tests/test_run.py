"""`proxytta run` end to end on a video paired with an LD06 stream over a pty, `record` → `replay`, the config and
its ranges, and the one-line errors of run, replay and the bench worker."""
import json
import os
import subprocess
import sys
import threading
import time
import tty

import cv2
import numpy as np
import pytest

from proxytta_edge.adapters import open_source
from proxytta_edge.adapters.serial_sensors import encode_ld06
from proxytta_edge.cli import main
from proxytta_edge.defaults import DEFAULT_BUNDLE

T_BELOW = [[0, 1, 0, 0], [0, 0, 1, 0.10], [1, 0, 0, 0], [0, 0, 0, 1]]  # lidar 10 cm below the camera, 0° ahead


def lidar_turn() -> bytes:
    """One LD06 revolution (30 packets, 12 points each) with ranges over the front half."""
    out = b""
    for k in range(31):
        degs = [(k * 12 + j) % 360 for j in range(12)]
        dist = [1500 + 10 * (d % 30) if (d < 30 or d > 330) and k < 30 else 0 for d in degs]
        out += encode_ld06(3600, degs[0], degs[-1], dist, [200] * 12, k)
    return out


def write_clip(path, frames: int, width: int, height: int, blur: int = 9):
    """A small MJPG video of blurred noise (textured frames, so the network has something to see)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (width, height))
    rng = np.random.default_rng(0)
    for _ in range(frames):
        writer.write(cv2.GaussianBlur(rng.integers(0, 255, (height, width, 3), dtype=np.uint8), (blur, blur), 3))
    writer.release()
    return path


@pytest.fixture
def video(tmp_path):
    return write_clip(tmp_path / "clip.avi", 6, 320, 240)


@pytest.fixture
def lidar_pty():
    """A real pseudo-terminal: the test writes LD06 bytes into the master end, the kit reads the slave."""
    master, slave = os.openpty()
    tty.setraw(slave)  # as pyserial will: no line buffering or echo before the kit opens the port
    stop = threading.Event()

    def feed():
        turn = lidar_turn()
        while not stop.is_set():
            os.write(master, turn)
            time.sleep(0.05)

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    yield os.ttyname(slave)
    stop.set()
    th.join(1)
    os.close(master)
    os.close(slave)


def test_run_end_to_end_on_camera_plus_lidar(tmp_path, video, lidar_pty, capsys):
    ext = tmp_path / "T.json"
    ext.write_text(json.dumps({"T_cam_from_sensor": T_BELOW}))
    state, preds, rec = tmp_path / "state.safetensors", tmp_path / "pred", tmp_path / "rec"
    uri = f"cam:{video}?fx=260&cx=160&cy=120+serial://{lidar_pty}?model=ld06&extrinsics={ext}&tolerance=5"
    code = main(["run", "--bundle", str(DEFAULT_BUNDLE), "--source", uri, "--frames", "4", "--state", str(state),
                 "--predictions", str(preds), "--record", str(rec), "--method", "proxytta-fast"])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "done: 4 frames" in out.out
    assert state.stat().st_size > 0 and "state saved" in out.err
    pngs = sorted(preds.glob("run-*/*.png"))  # in this start's run folder
    assert len(pngs) == 4
    depth_mm = cv2.imread(str(pngs[0]), cv2.IMREAD_UNCHANGED)
    assert depth_mm.dtype == np.uint16 and depth_mm.shape == (240, 320) and depth_mm.max() > 0
    frames = list(open_source(f"folder:{rec}"))
    assert len(frames) == 4
    # frames got the lidar's points (a frame read before the first full revolution has none, by design)
    paired = [f for f in frames if (f.sparse > 0).any()]
    assert paired and all(0.5 < f.sparse[f.sparse > 0].min() < 2.0 for f in paired)
    # a restart resumes from the saved state
    code = main(["run", "--bundle", str(DEFAULT_BUNDLE), "--source", f"folder:{rec}", "--frames", "2",
                 "--state", str(state), "--method", "proxytta-fast"])
    assert code == 0 and f"resumed from {state}" in capsys.readouterr().err


def test_record_then_replay_round_trip(tiny_bundle, tmp_path, capsys):
    out = tmp_path / "rec"
    uri = "synthetic:indoor?frames=3&size=48x64&sparse=uniform:0.02&seed=5"
    assert main(["record", "--source", uri, "--out", str(out)]) == 0
    rec = list(open_source(f"folder:{out}"))
    orig = list(open_source(uri))
    assert len(rec) == 3
    for a, b in zip(rec, orig):
        assert np.array_equal(a.rgb, b.rgb)
        assert np.abs(a.sparse - b.sparse).max() <= 1.25e-3 and np.abs(a.gt - b.gt).max() <= 1.25e-3
    capsys.readouterr()
    assert main(["replay", "--bundle", str(tiny_bundle), "--data", f"folder:{out}?sparse=native", "--trials", "1",
                 "--methods", "none,lz", "--json", "--quiet"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["frames"] == 3 and res["methods"]["lz"]["mae_mm"]["mean"] > 0


@pytest.mark.parametrize("text, expect", [
    ('[run]\nsource = "cam:0"\nthreds = 2\n', "config.toml:3: unknown key 'threds' in [run]"),
    ('[run]\nsource = "cam:0"\n\n[guard]\nloss_factor = "big"\n', "config.toml:5: [guard] loss_factor must be int or float"),
    ('[run]\nmode = "fast"\n', "config.toml:2: [run] mode must be one of"),
    ('[sensors]\nx = 1\n', "config.toml:1: unknown section [sensors]"),
    # ranges, not only types
    ('[method]\ninner_iter = -1\n', "config.toml:2: [method] inner_iter must be ≥ 0, got -1"),
    ('[method]\nlr = -1.0\n', "config.toml:2: [method] lr must be > 0, got -1.0"),
    ('[run]\nsource = "cam:0"\nthreads = 0\n', "config.toml:3: [run] threads must be ≥ 1, got 0"),
    ('[run]\nstate_every = 0\n', "config.toml:2: [run] state_every must be ≥ 1, got 0"),
    ('[guard]\ncollapse_bound_frac = 1.5\n', "config.toml:2: [guard] collapse_bound_frac must be > 0 and ≤ 1"),
])
def test_bad_config_is_refused_with_its_line_before_any_device(tmp_path, capsys, text, expect):
    cfg = tmp_path / "config.toml"
    cfg.write_text(text)
    # the source would fail too (no camera 0 here); the config error must come first
    assert main(["run", "--config", str(cfg), "--source", "cam:99"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0]


def test_example_config_is_valid():
    from proxytta_edge.config import load_config

    cfg = load_config(DEFAULT_BUNDLE.parents[1] / "deploy" / "config.example.toml")
    assert cfg["run"]["method"] == "proxytta-fast"


@pytest.mark.parametrize("argv, expect", [
    (["--state-every", "0"], "--state-every must be ≥ 1, got 0"),
    (["--threads", "0"], "--threads must be ≥ 1, got 0"),
    (["--lr", "-1"], "--lr must be > 0, got -1.0"),
    (["--inner-iter", "-1"], "--inner-iter must be ≥ 0, got -1"),
    (["--max-failures", "0"], "--max-failures must be ≥ 1, got 0"),
])
def test_run_flags_out_of_range_are_one_line(capsys, argv, expect):
    assert main(["run", "--source", "cam:99", *argv]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0] and "Traceback" not in err[0]


def test_example_config_is_generated_from_the_declaration():
    from proxytta_edge.edge_runtime.run_options import OPTIONS, render_config_example

    text = (DEFAULT_BUNDLE.parents[1] / "deploy" / "config.example.toml").read_text()
    assert text == render_config_example(), "regenerate: python -m proxytta_edge.edge_runtime.run_options > deploy/config.example.toml"
    for opt in OPTIONS:  # every option is in the example and (when it has one) in `run --help`
        assert (f"{opt.name} = " in text) == opt.toml
    helptext = subprocess.run([sys.executable, "-m", "proxytta_edge.cli", "run", "--help"],
                                            capture_output=True, text=True, check=True).stdout
    assert all(o.flag in helptext for o in OPTIONS if o.cli)


def test_source_that_fails_to_open_restores_the_signal_handlers(tiny_bundle, capsys):
    import signal

    before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    assert main(["run", "--bundle", str(tiny_bundle), "--source", "tum:/nonexistent/folder"]) == 1
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("proxytta run: error:") and "does not exist" in err[-1]


def test_replay_of_a_live_source_and_zero_frames_are_one_line(tiny_bundle, capsys):
    assert main(["replay", "--bundle", str(tiny_bundle), "--data", "cam:0", "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'cam:0' is a live sensor; replay needs a recording with ground truth" in err[0]
    assert main(["replay", "--bundle", str(tiny_bundle), "--frames", "0", "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--frames must be at least 1, got 0" in err[0]


def test_bench_worker_unknown_method_is_one_line(tiny_bundle):
    out = subprocess.run([sys.executable, "-m", "proxytta_edge.edge_runtime.bench.worker", "--bundle", str(tiny_bundle),
                                        "--method", "nope"], capture_output=True, text=True)
    err = out.stderr.strip().splitlines()
    assert out.returncode == 1 and len(err) == 1 and "unknown method 'nope'" in err[0]


_POOL_OF_RUN = """
import json, sys
from proxytta_edge.cli import main
from proxytta_edge.edge_runtime.bundle import shared_pool_threads, shared_thread_pool
code = main(sys.argv[1:], shared_pool=True)
print(json.dumps({"code": code, "shared": shared_thread_pool(), "threads": shared_pool_threads()}))
"""


def test_a_config_only_threads_reaches_the_onnxruntime_pool(tiny_bundle, tmp_path):
    """The systemd path gives `threads` in the config file alone: the process-wide onnxruntime pool is sized from
    the merged options, not from the command line before the config is read. In a subprocess: the pool is the
    process's for good."""
    from tests.conftest import TINY_STREAM

    cfg = tmp_path / "config.toml"
    cfg.write_text(f'[run]\nthreads = 1\nbundle = "{tiny_bundle}"\nsource = "{TINY_STREAM}"\nframes = 1\n'
                   'method = "lz"\n')
    res = subprocess.run([sys.executable, "-c", _POOL_OF_RUN, "run", "--config", str(cfg)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report == {"code": 0, "shared": True, "threads": 1}


def test_record_refuses_a_recording_folder_unless_it_appends(tmp_path, capsys):
    from tests.conftest import TINY_STREAM

    out = tmp_path / "rec"
    assert main(["record", "--source", TINY_STREAM, "--out", str(out), "--frames", "2"]) == 0
    assert main(["record", "--source", TINY_STREAM, "--out", str(out), "--frames", "2"]) == 1
    assert "already holds a recording" in capsys.readouterr().err
    assert main(["record", "--source", TINY_STREAM, "--out", str(out), "--frames", "3", "--append"]) == 0
    assert [f.index for f in open_source(f"folder:{out}")] == [0, 1, 0, 1, 2]
