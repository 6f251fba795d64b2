"""The device service under faults, with real parts: a camera (a video file behind a /dev path, read by OpenCV)
that disappears, SIGTERM to a real `proxytta run` process, real onnxruntime sessions raising their own
exceptions, an LD06 byte stream with garbage over a pty, state files resumed, refused and killed mid-write."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from proxytta_edge.edge_runtime.run_options import RunOptions
from proxytta_edge.edge_runtime.service import Service, ServiceError
from tests.test_run import T_BELOW, lidar_turn, write_clip

REPO = Path(__file__).resolve().parents[1]
STREAM = "synthetic:indoor?frames={n}&size=48x64&sparse=uniform:0.02&seed=5"


def options(bundle: Path, **run) -> RunOptions:
    opts = RunOptions.defaults()
    opts.run.update(bundle=str(bundle), status_every_s=60.0, **run)
    return opts


def quiet_service(opts: RunOptions, **kw) -> tuple[Service, list[str]]:
    lines: list[str] = []
    return Service(opts, out=lines.append, err=lines.append, **kw), lines


@pytest.fixture
def shm_video():
    """A video file under /dev/shm: a `cam:/dev/...` path is a live camera to the kit, and OpenCV opens the file
    behind it, so a real VideoCapture delivers frames, fails at the end and is reopened like a replugged camera."""
    path = write_clip(Path("/dev/shm") / f"proxytta-test-{uuid.uuid4().hex[:8]}.avi", 8, 64, 48, blur=5)
    yield path
    for p in (path, path.with_suffix(".gone")):
        if p.exists():
            p.unlink()


def test_sigterm_while_the_source_blocks_exits_within_5_s_with_the_state_saved(tiny_bundle, shm_video, tmp_path):
    state = tmp_path / "state.safetensors"
    cmd = [sys.executable, "-m", "proxytta_edge.cli", "run", "--bundle", str(tiny_bundle), "--source",
           f"cam:{shm_video}?fx=60&timeout=1", "--state", str(state), "--state-every", "100000",
           "--status-every-s", "0.01", "--method", "lz"]
    # stderr to a file, not a pipe: nobody reads it while the loop runs, and a full pipe would block the service
    err_log = tmp_path / "stderr.log"
    with open(err_log, "w") as err_fh:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err_fh, text=True, cwd=REPO)
    try:
        deadline = time.monotonic() + 120
        line = ""
        adapted = re.compile(r"^\[[1-9]\d* frames\]")  # a status line after at least one adapted frame
        while not adapted.match(line) and time.monotonic() < deadline:  # it adapts on the camera's frames
            line = proc.stdout.readline()
            assert line or proc.poll() is None, err_log.read_text()
        assert adapted.match(line), line
        shm_video.rename(shm_video.with_suffix(".gone"))  # the camera is gone: the source waits for it, forever
        time.sleep(2.0)
        assert proc.poll() is None
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        elapsed = time.monotonic() - t0
        err = err_log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert elapsed < 5.0, f"took {elapsed:.1f} s to stop"
    assert f"state saved: {state}" in err and "stopped: SIGTERM received" in out
    from safetensors import safe_open

    with safe_open(str(state), framework="pt") as fh:
        meta = json.loads(fh.metadata()["meta"])
    assert meta["method"] == "lz" and meta["frames"] >= 1


def _ort_error_session(bundle_dir: Path):
    """A real onnxruntime session that fails on this bundle's frames: the encoder of the shipped 240×320
    bundle, fed 48×64 inputs, raises onnxruntime's own InvalidArgument (which derives from Exception only)."""
    from proxytta_edge.edge_runtime.bundle import load_bundle

    big = load_bundle(REPO / "bundles" / "default")
    return big.session(big.manifest["variants"]["fast"]["graphs"]["encode"])


def test_onnxruntime_errors_are_counted_and_n_in_a_row_end_the_run_non_zero(tiny_bundle, tmp_path):
    from onnxruntime.capi.onnxruntime_pybind11_state import InvalidArgument

    state = tmp_path / "state.safetensors"
    opts = options(tiny_bundle, source=STREAM.format(n=40), state=str(state), max_failures=3, method="lz")
    seen: list[type] = []

    def on_frame(n, frame, result):
        if n == 2:  # from the fourth frame on, every encode fails inside onnxruntime
            service.engine.encode = _ort_error_session(tiny_bundle)

    service, lines = quiet_service(opts, on_frame=on_frame, on_error=lambda n, exc: seen.append(type(exc)))
    with pytest.raises(ServiceError, match="3 frames in a row failed .*InvalidArgument"):
        service.run()
    assert seen == [InvalidArgument] * 3
    assert service.processed == 3 and service.failures == 3
    assert state.is_file() and any(l.startswith("state saved") for l in lines)


def test_intermittent_onnxruntime_errors_are_counted_and_the_run_goes_on(tiny_bundle):
    opts = options(tiny_bundle, source=STREAM.format(n=8), max_failures=3, method="lz")
    good = {}

    def on_frame(n, frame, result):
        if n == 1:
            good["encode"] = service.engine.encode
            service.engine.encode = _ort_error_session(tiny_bundle)

    def on_error(n, exc):
        if service.consecutive_failures == 2:  # two in a row, then the session works again
            service.engine.encode = good["encode"]

    service, lines = quiet_service(opts, on_frame=on_frame, on_error=on_error)
    assert service.run() == 0
    assert (service.received, service.processed, service.failures) == (8, 6, 2)
    assert sum("failed (InvalidArgument" in l for l in lines) == 2
    assert "done: 6 frames" in lines[-1] and "2 failed frames" in lines[-1]


def test_garbage_and_truncated_lidar_packets_are_counted_without_a_crash(tiny_bundle, tmp_path):
    """A camera paired with an LD06 over a real pty whose byte stream carries noise, cut packets and bad CRCs."""
    import threading
    import tty

    video = write_clip(tmp_path / "clip.avi", 12, 64, 48, blur=5)
    ext = tmp_path / "T.json"
    ext.write_text(json.dumps({"T_cam_from_sensor": T_BELOW}))
    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()
    rng = np.random.default_rng(3)

    def feed():
        turn = lidar_turn()
        while not stop.is_set():
            bad = bytearray(turn[:47])
            bad[20] ^= 0xFF  # a packet with a wrong CRC
            junk = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
            os.write(master, junk + turn[:30] + bytes(bad) + turn)  # noise, a cut packet, a bad one, a good turn
            time.sleep(0.05)

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        uri = f"cam:{video}?fx=60+serial://{os.ttyname(slave)}?model=ld06&extrinsics={ext}&tolerance=5"
        service, _ = quiet_service(options(tiny_bundle, source=uri, method="lz"))
        stats = {}
        service.on_frame = lambda n, f, r: stats.update(service.source.ranges.stats)
        assert service.run() == 0
    finally:
        stop.set()
        th.join(1)
        os.close(master)
        os.close(slave)
    assert service.processed == 12 and service.failures == 0
    assert stats["bad_checksum"] > 0 and stats["discarded_bytes"] > 64 and stats["scans"] > 0


def test_resume_keeps_the_configured_lr_and_restores_moments_and_step(tiny_bundle, tmp_path):
    from proxytta_edge.edge_runtime.statefile import load_state

    state = tmp_path / "state.safetensors"
    first, _ = quiet_service(options(tiny_bundle, source=STREAM.format(n=3), state=str(state), method="lz"))
    first.run()
    saved, _ = load_state(state)
    opts = options(tiny_bundle, source=STREAM.format(n=3), state=str(state), method="lz")
    opts.overrides["lr"] = 1e-3
    second, lines = quiet_service(opts)
    engine = second.build_engine()
    assert engine.optimizer.param_groups[0]["lr"] == 1e-3  # not the saved 2e-4
    assert any("keeping the configured lr 0.001 (the state had 0.0002)" in l for l in lines)
    st = engine.optimizer.state[0]
    assert st["step"].item() == 9  # 3 frames × 3 steps
    np.testing.assert_array_equal(st["exp_avg"].numpy(), saved["opt.0.exp_avg"].numpy().reshape(st["exp_avg"].shape))


def test_a_resumed_runs_summary_counts_its_own_steps(tiny_bundle, tmp_path):
    """The state carries the engine's counters over; the done line and the status lines count this run's only."""
    state = tmp_path / "state.safetensors"
    first, _ = quiet_service(options(tiny_bundle, source=STREAM.format(n=3), state=str(state), method="lz"))
    assert first.run() == 0
    second, lines = quiet_service(options(tiny_bundle, source=STREAM.format(n=2), state=str(state), method="lz"))
    assert second.run() == 0
    assert second.engine.stats.steps == 15  # 5 frames × 3 steps in all
    assert lines[-1].startswith("done: 2 frames, 6 adaptation steps"), lines[-1]


@pytest.mark.parametrize("damage", ["other-method", "corrupt"])
def test_a_refused_state_file_is_moved_aside_never_overwritten(tiny_bundle, tmp_path, damage):
    state = tmp_path / "state.safetensors"
    first, _ = quiet_service(options(tiny_bundle, source=STREAM.format(n=2), state=str(state), method="lz"))
    first.run()
    if damage == "corrupt":
        state.write_bytes(state.read_bytes()[:100])
    original = state.read_bytes()
    method = "lz-lsm" if damage == "other-method" else "lz"
    second, lines = quiet_service(options(tiny_bundle, source=STREAM.format(n=2), state=str(state), method=method))
    assert second.run() == 0
    aside = list(tmp_path.glob("state.safetensors.rejected-*"))
    assert len(aside) == 1 and aside[0].read_bytes() == original
    want = "saved by method 'lz', this run uses 'lz-lsm'" if damage == "other-method" else "corrupt state file"
    assert any(want in l and aside[0].name in l for l in lines)
    assert state.is_file() and state.read_bytes() != original  # the new run's own state


def test_kill_9_during_a_state_write_leaves_the_previous_state_intact(tmp_path):
    """SIGKILL a process that saves a large state again and again; the file always holds one complete save."""
    from proxytta_edge.adapters.atomic import remove_stale_temps
    from proxytta_edge.edge_runtime.statefile import load_state

    path = tmp_path / "state.safetensors"
    code = f"""
import torch
from proxytta_edge.edge_runtime.statefile import save_state
v = 0
while True:
    save_state({str(path)!r}, {{"w": torch.full((4_000_000,), float(v))}}, {{"version": v}})
    v += 1
"""
    for attempt in range(4):
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO)
        deadline = time.monotonic() + 60
        while not path.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.15 + 0.1 * attempt)  # somewhere inside a later write
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        tensors, meta = load_state(path)
        assert float(tensors["w"][0]) == float(tensors["w"][-1]) == meta["version"]
        remove_stale_temps(path)
        assert not list(tmp_path.glob(".state.safetensors.*.tmp"))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_second_signal_exits_at_once(sig):
    """The first signal asks the service to stop (and save); a second one, while that stop is still under way (a
    slow state write, a hung device), ends the process at once with 128 + the signal, saying why."""
    code = ("import os, signal, time\n"
            "from proxytta_edge.edge_runtime.run_options import RunOptions\n"
            "from proxytta_edge.edge_runtime.service import Service\n"
            "s = Service(RunOptions.defaults(), out=print, err=print)\n"
            "with s.handle_signals():\n"
            f"    os.kill(os.getpid(), {int(sig)})\n"
            "    print('first:', s.stop_reason, s.stop_event.is_set(), flush=True)\n"
            f"    os.kill(os.getpid(), {int(sig)})\n"
            "    time.sleep(20)\n"
            "    print('still running', flush=True)\n")
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert proc.returncode == 128 + int(sig), proc.stderr
    assert time.monotonic() - t0 < 15 and "still running" not in proc.stdout
    assert f"first: {sig.name} received True" in proc.stdout
    assert f"second {sig.name}: exiting at once" in proc.stderr


def _files(folder: Path) -> dict[str, bytes]:
    """Every file of a run, or of every run in a folder of runs (not the folder's run sequence, which moves)."""
    from proxytta_edge.edge_runtime.runs import SEQUENCE_FILE

    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != SEQUENCE_FILE}


def test_two_runs_with_the_same_record_and_predictions_both_start_and_keep_the_first_runs_files(tiny_bundle,
                                                                                                 tmp_path):
    """A restarted service (systemd) meets the folders of its last run: each start records and predicts into a
    run folder of its own, the first run's files stay byte for byte, folder:RECORD reads both runs in order."""
    from proxytta_edge.adapters import open_source

    rec, preds = tmp_path / "rec", tmp_path / "pred"
    opts = options(tiny_bundle, source=STREAM.format(n=3), record=str(rec), predictions=str(preds), method="lz")
    first, _ = quiet_service(opts)
    assert first.run() == 0
    before_rec, before_pred = _files(rec), _files(preds)
    second, lines = quiet_service(opts)
    assert second.run() == 0
    assert first.run_id != second.run_id and f"run {second.run_id}: recording in {rec / second.run_id}" in lines[0]
    after_rec, after_pred = _files(rec), _files(preds)
    assert {k: after_rec[k] for k in before_rec} == before_rec and {k: after_pred[k] for k in before_pred} == before_pred
    assert sorted(p.name for p in (preds / second.run_id).glob("*.png")) == ["000000.png", "000001.png", "000002.png"]
    frames = list(open_source(f"folder:{rec}"))
    assert [f.index for f in frames] == [0, 1, 2, 0, 1, 2]
    assert len(open_source(f"folder:{rec / first.run_id}")) == 3


def test_append_continues_one_recording_and_one_numbering_across_starts(tiny_bundle, tmp_path):
    from proxytta_edge.adapters import open_source

    rec, preds = tmp_path / "rec", tmp_path / "pred"
    opts = options(tiny_bundle, source=STREAM.format(n=3), record=str(rec), predictions=str(preds), method="lz",
                   append=True)
    for _ in range(2):
        service, _ = quiet_service(opts)
        assert service.run() == 0 and service.run_id is None
    assert sorted(p.name for p in preds.glob("*.png")) == [f"{k:06d}.png" for k in range(6)]
    src = open_source(f"folder:{rec}")
    assert [r["n"] for r in src.records] == list(range(6)) and [f.index for f in src] == [0, 1, 2] * 2
    assert json.loads((rec / "recording.json").read_text())["frames"] == 6


def test_kill_9_mid_run_then_a_restart_keeps_the_state_and_the_recording(tiny_bundle, tmp_path):
    """SIGKILL (no handler runs) a real `proxytta run` that records and saves its state every two frames; what it
    left must serve the next start: the state resumes, the killed run's recording reads (every committed frame
    whole), and the restart records a run of its own beside it without touching it."""
    from proxytta_edge.adapters import open_source

    state, rec = tmp_path / "state.safetensors", tmp_path / "rec"
    cmd = [sys.executable, "-m", "proxytta_edge.cli", "run", "--bundle", str(tiny_bundle), "--method", "lz",
           "--state", str(state), "--state-every", "2", "--record", str(rec), "--status-every-s", "0.2"]
    err_log = tmp_path / "stderr.log"
    with open(err_log, "w") as err_fh:
        proc = subprocess.Popen([*cmd, "--source", STREAM.format(n=100000)], stdout=subprocess.PIPE, stderr=err_fh,
                                text=True, cwd=REPO)
    try:
        deadline, line = time.monotonic() + 120, ""
        while "state saved at" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, err_log.read_text()
        time.sleep(1.0)  # past a commit of the recording (every 0.5 s)
        proc.kill()
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    (killed,) = [p for p in rec.iterdir() if p.is_dir()]
    kept = _files(killed)
    frames = list(open_source(f"folder:{killed}"))
    assert len(frames) >= 1 and all(f.rgb.shape == (48, 64, 3) for f in frames)
    restart, lines = quiet_service(options(tiny_bundle, source=STREAM.format(n=3), state=str(state), record=str(rec),
                                           method="lz"))
    assert restart.run() == 0
    assert f"state: resumed from {state}" in "\n".join(lines)
    assert {k: v for k, v in _files(killed).items() if k in kept} == kept
    runs = sorted(p for p in rec.iterdir() if p.is_dir())
    assert len(runs) == 2 and runs[0] == killed and len(open_source(f"folder:{runs[1]}")) == 3
    assert len(open_source(f"folder:{rec}")) == len(frames) + 3


def test_run_folders_follow_the_start_order_whatever_the_clock(tiny_bundle, tmp_path, monkeypatch):
    """Eleven starts into one record folder, the last on a board whose clock went back to 1970 (no real-time
    clock): folder:RECORD reads the runs in the order they started (`run-000010` after `run-000002`), numbered by
    the folder's sequence, not by the time."""
    from proxytta_edge.adapters import open_source
    from proxytta_edge.edge_runtime.runs import SEQUENCE_FILE

    rec = tmp_path / "rec"
    opts = options(tiny_bundle, source=STREAM.format(n=1), record=str(rec), method="lz")
    engine, started = None, []
    for k in range(11):
        if k == 10:
            real_gmtime = time.gmtime
            monkeypatch.setattr(time, "gmtime", lambda secs=None: real_gmtime(0))
        service, _ = quiet_service(opts)
        if engine is not None:
            service.engine = engine  # one engine for every start: the test is about the folders
        assert service.run() == 0
        engine = service.engine
        started.append(service.run_id)
    assert open_source(f"folder:{rec}").sensor_meta["runs"] == started
    assert started[-1] == "run-000011" and (rec / SEQUENCE_FILE).read_text() == "11\n"


def test_a_lost_or_damaged_run_sequence_never_reuses_a_run(tiny_bundle, tmp_path):
    from proxytta_edge.adapters.errors import KitError
    from proxytta_edge.edge_runtime.runs import SEQUENCE_FILE, next_run_id

    rec, preds = tmp_path / "rec", tmp_path / "pred"
    for _ in range(3):
        (rec / next_run_id(rec, preds)).mkdir(parents=True)
    (rec / SEQUENCE_FILE).unlink()  # lost: the run folders there still count
    (preds / SEQUENCE_FILE).write_text("1\n")  # stale: the highest wins
    assert next_run_id(rec, preds) == "run-000004"
    (rec / SEQUENCE_FILE).write_text("garbage")
    with pytest.raises(KitError, match=f"{SEQUENCE_FILE}: expected the last run number"):
        next_run_id(rec)
