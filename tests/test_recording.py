"""The kit's own `folder:` recording format: round trip, clipping, crash safety, atomic writes, errors."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from proxytta_edge.adapters import Frame, SourceError, open_source
from proxytta_edge.adapters.recording import DEPTH_MAX_M, RecordingWriter

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
STEP = 1 / 800  # 1.25 mm


def _frame(i: int, rng: np.random.Generator, h: int = 30, w: int = 40, gt: bool = True) -> Frame:
    dense = rng.uniform(0.2, 80.0, (h, w)).astype(np.float32)
    dense[rng.random((h, w)) < 0.1] = 0
    sparse = np.where(rng.random((h, w)) < 0.05, dense, 0).astype(np.float32)
    meta = {"pose": np.eye(4) * (i + 1), "exposure_us": np.float32(8000 + i), "tags": ["a", i],
            "stereo_depth": rng.uniform(0, 20, (h, w)).astype(np.float32), "confidence": rng.random((h, w)) > 0.5}
    K = np.array([[300.0 + i, 0, 20], [0, 301, 15], [0, 0, 1]])
    return Frame(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), sparse, dense if gt else None, K,
                 t=100.0 + i / 30, source="synthetic:test", index=10 + i, meta=meta)


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    frames = [_frame(i, rng, gt=i != 2) for i in range(4)]
    with RecordingWriter(tmp_path / "rec", sensor_meta={"camera": "test", "rate_hz": 30}) as w:
        for f in frames:
            w.write(f)
    assert w.count == 4 and w.clipped == 0
    header = json.loads((tmp_path / "rec" / "recording.json").read_text())
    assert header["depth_units_per_m"] == 800 and header["frames"] == 4 and header["sensor"]["rate_hz"] == 30
    src = open_source(f"folder:{tmp_path / 'rec'}")
    assert len(src) == 4 and src.native_sparse
    info = src.info()
    assert (info["frames"], info["height"], info["width"]) == (4, 30, 40) and info["sensor"]["camera"] == "test"
    for a, b in zip(frames, src):
        np.testing.assert_array_equal(b.rgb, a.rgb)
        assert np.abs(b.sparse - a.sparse).max() <= STEP / 2 + 1e-6
        np.testing.assert_array_equal(b.sparse > 0, a.sparse > 0)
        if a.gt is None:
            assert b.gt is None
        else:
            assert np.abs(b.gt - a.gt).max() <= STEP / 2 + 1e-6
        np.testing.assert_array_equal(b.K, a.K)
        assert (b.t, b.index, b.meta["recorded_source"]) == (a.t, a.index, "synthetic:test")
        np.testing.assert_array_equal(b.meta["pose"], a.meta["pose"])
        assert b.meta["exposure_us"] == float(a.meta["exposure_us"]) and b.meta["tags"] == a.meta["tags"]
        assert b.meta["stereo_depth"].dtype == np.float32
        assert np.abs(b.meta["stereo_depth"] - a.meta["stereo_depth"]).max() <= STEP / 2 + 1e-6
        np.testing.assert_array_equal(b.meta["confidence"], a.meta["confidence"])


def test_round_trip_real_lidar(tmp_path):
    if not REAL.is_dir():
        pytest.skip(f"real samples folder {REAL} absent")
    src = open_source(f"kitti-raw:{REAL / 'kitti_raw_2011_09_26'}?frames=0:2")
    with RecordingWriter(tmp_path / "rec", sensor_meta={"from": src.uri.raw}) as w:
        for f in src:
            w.write(f)
    back = open_source(f"folder:{tmp_path / 'rec'}")
    for a, b in zip(src, back):
        np.testing.assert_array_equal(b.sparse > 0, a.sparse > 0)  # every lidar point survives
        assert np.abs(b.sparse - a.sparse).max() <= STEP / 2 + 1e-5
        np.testing.assert_array_equal(b.rgb, a.rgb)
        assert b.gt is None and b.t == a.t


def test_clipping_is_counted_and_warned(tmp_path):
    f = _frame(0, np.random.default_rng(1))
    f.gt[0, :5] = 95.0
    f.gt[1, 0] = 1e-4  # below half a step: still a measurement
    with pytest.warns(UserWarning, match="5 depth pixels beyond 81.92 m"):
        with RecordingWriter(tmp_path, sensor_meta={}) as w:
            w.write(f)
    assert w.clipped == 5
    assert json.loads((tmp_path / "recording.json").read_text())["clipped_pixels"] == 5
    back = open_source(f"folder:{tmp_path}")[0]
    np.testing.assert_allclose(back.gt[0, :5], DEPTH_MAX_M, atol=1e-5)
    assert back.gt[1, 0] == pytest.approx(STEP)


def _record(path: Path, n: int) -> list[Frame]:
    rng = np.random.default_rng(2)
    frames = [_frame(i, rng) for i in range(n)]
    with RecordingWriter(path, sensor_meta={}) as w:
        for f in frames:
            w.write(f)
    return frames


def test_crash_leftovers_still_read(tmp_path):
    frames = _record(tmp_path, 5)
    index = tmp_path / "index.jsonl"
    lines = index.read_bytes().split(b"\n")
    index.write_bytes(b"\n".join(lines[:4]) + b"\n" + lines[4][: len(lines[4]) // 2])  # last line cut short
    (tmp_path / "rgb" / "000003.png").unlink()  # and frame 3 lost its image
    (tmp_path / "rgb" / ".000005.png.x1.tmp").write_bytes(b"half an image")  # a temp file left by the crash
    src = open_source(f"folder:{tmp_path}")
    assert len(src) == 3 and src.skipped == 1 and src.partial_tail
    assert [f.index for f in src] == [frames[i].index for i in range(3)]
    np.testing.assert_array_equal(src[2].rgb, frames[2].rgb)


def test_append_after_a_crash_cuts_the_partial_line_and_numbers_on(tmp_path):
    """Appending to a recording whose writer was killed mid-append: the partial tail line goes, numbering resumes
    after the last committed frame (its orphaned files are overwritten), and the reader sees one stream."""
    frames = _record(tmp_path, 3)
    index = tmp_path / "index.jsonl"
    lines = index.read_bytes().split(b"\n")
    index.write_bytes(b"\n".join(lines[:2]) + b"\n" + lines[2][:20])  # frame 2's line cut short
    rng = np.random.default_rng(9)
    more = [_frame(10 + i, rng) for i in range(2)]
    with RecordingWriter(tmp_path, sensor_meta={}, append=True) as w:
        assert w.count == 2
        for f in more:
            w.write(f)
    src = open_source(f"folder:{tmp_path}")
    assert not src.partial_tail and [r["n"] for r in src.records] == [0, 1, 2, 3]
    assert [f.index for f in src] == [frames[0].index, frames[1].index, more[0].index, more[1].index]
    np.testing.assert_array_equal(src[2].rgb, more[0].rgb)
    assert json.loads((tmp_path / "recording.json").read_text())["frames"] == 4


def test_a_folder_of_runs_reads_as_one_stream_and_names_its_runs(tmp_path):
    a, b = _record(tmp_path / "run-20260101T000000Z", 2), _record(tmp_path / "run-20260101T000001Z", 1)
    src = open_source(f"folder:{tmp_path}")
    assert [f.index for f in src] == [f.index for f in a + b]
    assert src.info()["sensor"]["runs"] == ["run-20260101T000000Z", "run-20260101T000001Z"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="nor a folder of runs"):
        open_source(f"folder:{tmp_path / 'empty'}")


def test_numbered_runs_read_in_number_order_after_clock_named_ones(tmp_path):
    """Name order would put run-000010 before run-000002's successors only by luck of padding, and an older kit's
    clock-named run (run-2026...) after every numbered one: the stream follows the start order instead."""
    old = _record(tmp_path / "run-20260101T000000Z", 1)
    two, ten = _record(tmp_path / "run-000002", 1), _record(tmp_path / "run-0000010", 1)
    src = open_source(f"folder:{tmp_path}")
    assert src.info()["sensor"]["runs"] == ["run-20260101T000000Z", "run-000002", "run-0000010"]
    assert [f.index for f in src] == [f.index for f in old + two + ten]


def test_killed_writer_leaves_completed_frames(tmp_path):
    """A real crash: SIGKILL a process while it records, then read what it left."""
    code = f"""
import numpy as np
from proxytta_edge.adapters import Frame
from proxytta_edge.adapters.recording import RecordingWriter
rng = np.random.default_rng(0)
with RecordingWriter({str(tmp_path)!r}, sensor_meta={{}}) as w:
    i = 0
    while True:
        d = rng.uniform(0.5, 10, (120, 160)).astype(np.float32)
        w.write(Frame(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), d * (rng.random(d.shape) < 0.05), d,
                      np.array([[100.0, 0, 80], [0, 100, 60], [0, 0, 1]]), t=i / 30, index=i,
                      meta={{"stereo_depth": d}}))
        i += 1
"""
    proc = subprocess.Popen([sys.executable, "-c", code])
    index = tmp_path / "index.jsonl"
    deadline = time.time() + 30
    while time.time() < deadline and (not index.is_file() or index.read_bytes().count(b"\n") < 5):
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    complete = index.read_bytes().count(b"\n")
    assert complete >= 5
    src = open_source(f"folder:{tmp_path}")
    assert complete - 1 <= len(src) <= complete  # at most the frame whose files were still being written
    assert [f.index for f in src] == list(range(len(src)))
    for f in src:
        assert f.gt.shape == (120, 160) and f.meta["stereo_depth"].shape == (120, 160)


def test_no_temporary_files_and_the_index_names_every_frame(tmp_path):
    _record(tmp_path, 2)
    files = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file())
    assert not [p for p in files if p.rsplit("/", 1)[-1].startswith(".")]  # no temp names left behind
    assert {"rgb/000000.png", "sparse/000001.png", "gt/000001.png", "extra/stereo_depth/000000.png",
            "index.jsonl", "recording.json"} <= set(files)
    lines = (tmp_path / "index.jsonl").read_text().splitlines()
    assert len(lines) == 2 and json.loads(lines[1])["n"] == 1


def test_errors(tmp_path):
    _record(tmp_path / "rec", 1)
    with pytest.raises(SourceError, match="already holds a recording"):
        RecordingWriter(tmp_path / "rec", sensor_meta={})
    with pytest.raises(SourceError, match="JSON-serialisable"):
        RecordingWriter(tmp_path / "other", sensor_meta={"obj": object()})
    (tmp_path / "rec" / "index.jsonl").rename(tmp_path / "rec" / "index.old")
    with pytest.raises(SourceError, match="missing index file"):
        open_source(f"folder:{tmp_path / 'rec'}")
    (tmp_path / "plain").mkdir()
    with pytest.raises(SourceError, match="not a recording"):
        open_source(f"folder:{tmp_path / 'plain'}")
    head = tmp_path / "rec" / "recording.json"
    head.write_text(json.dumps({**json.loads(head.read_text()), "version": 99}))
    with pytest.raises(SourceError, match="version 99"):
        open_source(f"folder:{tmp_path / 'rec'}")


def test_background_writer_drops_and_counts_rather_than_blocking(tmp_path):
    """A writer thread behind a one-frame queue, fed large frames as fast as the caller can: frames it cannot
    take are dropped and counted, the caller never waits for the disk, and what was kept is a valid recording."""
    rng = np.random.default_rng(4)
    frames = [_frame(i, rng, h=480, w=640) for i in range(30)]
    w = RecordingWriter(tmp_path / "rec", sensor_meta={}, background=True, block=False, queue_frames=1)
    kept = [w.write(f) for f in frames]  # a blocking put would never return False
    w.close(timeout=60)
    assert w.dropped == kept.count(False) > 0 and w.committed == kept.count(True)
    assert w.dropped + w.committed == 30
    src = open_source(f"folder:{tmp_path / 'rec'}")
    assert [f.index for f in src] == [f.index for f, k in zip(frames, kept) if k]
    assert json.loads((tmp_path / "rec" / "recording.json").read_text())["dropped"] == w.dropped


def test_batched_commits_make_far_fewer_syncs_per_frame(tmp_path):
    """6-8 fsyncs per frame before (an fsync and a folder fsync per image, one per index line); now one
    durability barrier and one index fsync per batch of up to 16 frames."""
    rng = np.random.default_rng(5)
    with RecordingWriter(tmp_path / "rec", sensor_meta={}, commit_every=16, commit_every_s=60) as w:
        for i in range(48):
            w.write(_frame(i, rng))
    assert w.committed == 48
    assert w.syncs / 48 <= 0.2, f"{w.syncs} syncs for 48 frames"
    assert len(open_source(f"folder:{tmp_path / 'rec'}")) == 48


def test_uncommitted_frames_are_not_in_the_recording(tmp_path):
    """The index is the commit point: files of a batch not yet committed do not make frames."""
    rng = np.random.default_rng(6)
    w = RecordingWriter(tmp_path / "rec", sensor_meta={}, commit_every=100, commit_every_s=60)
    for i in range(3):
        w.write(_frame(i, rng))
    assert (tmp_path / "rec" / "rgb" / "000002.png").is_file()  # the files are there ...
    assert (tmp_path / "rec" / "index.jsonl").read_bytes() == b""  # ... but no frame is committed yet
    w.close()
    assert len(open_source(f"folder:{tmp_path / 'rec'}")) == 3


def test_durability_is_written_once():
    """Every writer of the kit makes files durable through adapters/atomic.py (fsync_file, fsync_dir,
    make_durable): no other module calls os.fsync or reaches for libc's syncfs."""
    import ast

    root = Path(__file__).resolve().parents[1]
    offenders = []
    for folder in ("adapters", "edge_runtime", "export", "proxytta", "sweeps", "tools"):
        for path in sorted((root / folder).rglob("*.py")):
            if path == root / "adapters" / "atomic.py":
                continue
            text = path.read_text()
            for node in ast.walk(ast.parse(text)):
                if isinstance(node, ast.Attribute) and node.attr in ("fsync", "fdatasync", "syncfs"):
                    offenders.append(f"{path.relative_to(root)}:{node.lineno} {ast.unparse(node)}")
    assert not offenders, offenders
