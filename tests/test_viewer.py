"""`--rerun FILE.rrd` on replay and run: the recording the Rerun SDK loads back holds the logged entities."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from proxytta_edge.cli import main

from conftest import TINY_STREAM

FRAMES = 4


def entity_rows(path: Path) -> dict[str, int]:
    rows: dict[str, int] = {}
    for chunk in RrdReader(str(path)).store().stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def scalars(path: Path, entity: str) -> dict[int, float]:
    """frame -> value of a Scalars entity."""
    out = {}
    for chunk in RrdReader(str(path)).store().stream():
        if chunk.entity_path == entity:
            batch = chunk.to_record_batch()
            col = next(k for k in batch.schema.names if k.endswith("Scalars:scalars"))
            for frame, value in zip(batch.column("frame").to_pylist(), batch.column(col).to_pylist()):
                out[frame] = value[0]
    return out


def test_replay_rerun_file_holds_every_entity(tiny_bundle, tmp_path, capsys):
    rrd = tmp_path / "replay.rrd"
    assert main(["replay", "--bundle", str(tiny_bundle), "--data", TINY_STREAM, "--methods", "none,proxytta-fast",
                 "--trials", "1", "--frames", str(FRAMES), "--quiet", "--json", "--rerun", str(rrd)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rrd.is_file() and not list(tmp_path.glob(".replay.rrd.partial-*"))
    rows = entity_rows(rrd)
    per_frame = ["/world/camera/rgb", "/world/camera/sparse", "/world/camera/gt"]
    for method in ("none", "proxytta-fast"):
        per_frame += [f"/world/camera/prediction/{method}", f"/error/{method}", f"/metrics/{method}/mae_mm",
                      f"/monitor/{method}/decision", f"/timing/{method}/total_ms"]
    per_frame += ["/losses/proxytta-fast/loss", "/losses/proxytta-fast/loss_z", "/losses/proxytta-fast/loss_sm"]
    for entity in per_frame:  # one row per frame
        assert rows.get(entity) == FRAMES, (entity, rows.get(entity))
    assert rows["/world/camera"] == 1  # the pinhole: K does not change along the stream
    assert "/losses/none/loss" not in rows  # `none` does not adapt
    # the logged per-frame MAE is what replay scores: its mean over the frames is the replay's figure
    for method in ("none", "proxytta-fast"):
        mae = scalars(rrd, f"/metrics/{method}/mae_mm")
        assert sorted(mae) == list(range(FRAMES))
        assert np.mean(list(mae.values())) == pytest.approx(summary["methods"][method]["mae_mm"]["mean"], rel=1e-9)


def test_run_rerun_logs_before_and_after_adaptation(tiny_bundle, tmp_path, capsys):
    rrd = tmp_path / "run.rrd"
    assert main(["run", "--bundle", str(tiny_bundle), "--source", TINY_STREAM, "--method", "proxytta-fast",
                 "--frames", "3", "--rerun", str(rrd)]) == 0
    rows = entity_rows(rrd)
    for entity in ("/world/camera/rgb", "/world/camera/sparse", "/world/camera/prediction/none",
                   "/world/camera/prediction/proxytta-fast", "/error/proxytta-fast", "/losses/proxytta-fast/loss"):
        assert rows.get(entity) == 3, (entity, rows.get(entity))
    # before ≠ after: the adapted prediction moved away from the source network's
    assert scalars(rrd, "/metrics/none/mae_mm") != scalars(rrd, "/metrics/proxytta-fast/mae_mm")


@pytest.mark.parametrize("target, message", [("nope/x.rrd", "does not exist"),
                                             ("bad host:::", "cannot open bad host:::")])
def test_a_rerun_target_that_cannot_open_is_one_line(tiny_bundle, tmp_path, capsys, target, message):
    target = str(tmp_path / target) if target.endswith(".rrd") else target
    assert main(["replay", "--bundle", str(tiny_bundle), "--data", TINY_STREAM, "--methods", "none", "--quiet",
                 "--rerun", target]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and message in err, err


@pytest.mark.parametrize("argv", [["replay", "--rerun"], ["run", "--rerun", "x.rrd"]])
def test_rerun_flag_parses(argv):
    from proxytta_edge.cli import build_parser

    args = build_parser().parse_args(argv + (["--source", "x"] if argv[0] == "run" else []))
    assert args.rerun == ("spawn" if len(argv) == 2 else "x.rrd")
