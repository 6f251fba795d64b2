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


def pinhole(path: Path) -> dict[str, list]:
    """The logged Pinhole's components, read back from the recording: {component: [value per row]}."""
    for chunk in RrdReader(str(path)).store().stream():
        if chunk.entity_path == "/world/camera":
            batch = chunk.to_record_batch()
            return {k.split(":", 1)[1]: [v[0] for v in batch.column(k).to_pylist()]
                    for k in batch.schema.names if k.startswith("Pinhole:")}
    raise AssertionError(f"no /world/camera in {path}")


def test_run_logs_the_pinhole_of_the_frames_the_network_sees(tiny_bundle, tmp_path, capsys):
    """A 96×128 source into the 48×64 bundle: the Pinhole carries the K of the resized frames (half the source's),
    their resolution, RDF axes, the image plane in metres, and the depth images say millimetres (meter = 1000)."""
    from proxytta_edge.adapters import open_source
    from proxytta_edge.adapters.frame import center_crop_to_aspect, resize_frame
    from proxytta_edge.edge_runtime.viewer import IMAGE_PLANE_M

    source = "synthetic:indoor?frames=2&size=96x128&sparse=uniform:0.02&seed=5"
    rrd = tmp_path / "run.rrd"
    assert main(["run", "--bundle", str(tiny_bundle), "--source", source, "--method", "lz", "--frames", "2",
                 "--rerun", str(rrd)]) == 0
    src = open_source(source)[0]
    seen = resize_frame(center_crop_to_aspect(src, 48, 64), 48, 64)
    assert seen.K[0, 0] == pytest.approx(src.K[0, 0] / 2)
    cam = pinhole(rrd)
    assert len(cam["image_from_camera"]) == 1  # logged once: the camera does not change
    K = np.array(cam["image_from_camera"][0]).reshape(3, 3).T  # Rerun stores the matrix column-major
    np.testing.assert_allclose(K, seen.K, rtol=1e-6)
    assert cam["resolution"] == [[64.0, 48.0]]
    assert cam["image_plane_distance"] == [IMAGE_PLANE_M]
    import rerun as rr

    rdf = rr.components.ViewCoordinatesBatch(rr.ViewCoordinates.RDF).as_arrow_array().to_pylist()
    assert cam["camera_xyz"] == rdf
    depth_images = set()
    for chunk in RrdReader(str(rrd)).store().stream():
        batch = chunk.to_record_batch()
        if "DepthImage:meter" in batch.schema.names:
            depth_images.add(chunk.entity_path)
            assert {v[0] for v in batch.column("DepthImage:meter").to_pylist()} == {1000.0}, chunk.entity_path
    assert {"/world/camera/sparse", "/world/camera/gt", "/world/camera/prediction/lz"} <= depth_images


def test_a_failing_viewer_is_switched_off_with_one_warning_and_the_run_goes_on(tiny_bundle, tmp_path):
    """The Rerun SDK's own error (a depth image that is not 2-D) raised from the viewer on every frame from the
    third on: the run processes every frame, ends 0, says so once, and the recording keeps the frames before."""
    import dataclasses

    from proxytta_edge.edge_runtime.run_options import RunOptions
    from proxytta_edge.edge_runtime.service import VIEWER_MAX_FAILURES, Service
    from proxytta_edge.edge_runtime.viewer import LiveViewer, Viewer

    opts = RunOptions.defaults()
    opts.run.update(bundle=str(tiny_bundle), source=TINY_STREAM, method="lz", status_every_s=60.0)
    lines: list[str] = []
    service = Service(opts, out=lines.append, err=lines.append)
    rrd = tmp_path / "run.rrd"
    live = LiveViewer(Viewer(str(rrd)), service)
    calls = []

    def view(n, frame, result):
        calls.append(n)
        bad = dataclasses.replace(result, depth=np.repeat(result.depth[..., None], 3, -1))  # H×W×3
        live(n, frame, result if n < 2 else bad)

    service.viewer = view
    try:
        assert service.run() == 0
    finally:
        live.close()
    assert service.processed == 6 and service.failures == 0
    assert calls == [0, 1, 2, 3, 4][:2 + VIEWER_MAX_FAILURES]  # off after VIEWER_MAX_FAILURES in a row
    warnings = [l for l in lines if l.startswith("viewer:")]
    assert len(warnings) == 1 and "switched off" in warnings[0] and "DepthImage must be 2D" in warnings[0]
    assert entity_rows(rrd)["/world/camera/prediction/lz"] == 2


def test_the_live_viewer_uses_the_running_engines_sessions(tiny_bundle, tmp_path):
    """`none` beside the adapting method comes from the engine's own sessions (no second engine: no second set
    of onnxruntime sessions in memory) and is exactly what a non-adapting engine predicts."""
    import gc

    import onnxruntime as ort

    from proxytta_edge.edge_runtime.bundle import load_bundle
    from proxytta_edge.edge_runtime.engine import Engine
    from proxytta_edge.edge_runtime.run_options import RunOptions, resolve_method
    from proxytta_edge.edge_runtime.service import Service
    from proxytta_edge.edge_runtime.viewer import LiveViewer, Viewer

    opts = RunOptions.defaults()
    opts.run.update(bundle=str(tiny_bundle), source=TINY_STREAM, method="proxytta-fast", status_every_s=60.0,
                    frames=3)
    service = Service(opts, out=lambda s: None, err=lambda s: None)
    live = LiveViewer(Viewer(str(tmp_path / "run.rrd")), service)
    sessions, logged = [], []

    def alive() -> int:  # every onnxruntime session of this process (other tests' included)
        gc.collect()
        return sum(isinstance(o, ort.InferenceSession) for o in gc.get_objects())

    def view(n, frame, result):
        live(n, frame, result)
        sessions.append(alive() - before)
        logged.append((frame, live.source_prediction(service.engine, frame).depth))

    service.viewer = view
    before = alive()
    assert service.run() == 0
    live.close()
    engine = service.engine
    own = sum(s is not None for s in (engine.encode, engine.predict, engine.adapt, engine.proxy))
    assert sessions == [own] * 3
    bundle = load_bundle(tiny_bundle)
    none = Engine(bundle, resolve_method(bundle, "none", {}))
    for frame, depth in logged:
        np.testing.assert_allclose(depth, none.process(frame.rgb, frame.sparse).depth, rtol=1e-6, atol=1e-6)
