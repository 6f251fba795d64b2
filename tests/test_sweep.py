"""Sweeps on a local Ray instance (one per module, 2 CPUs): a grid's cells give exactly the figures of the
equivalent `replay` runs, a killed sweep resumes computing only the missing cells, a failing cell is reported and
the others complete; grid files, corruptions in URIs and the parameter rules."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from proxytta_edge.edge_runtime.metrics import METRICS
from proxytta_edge.cli import main
from proxytta_edge.sweeps.runner import connect
from proxytta_edge.sweeps.grid import Grid, GridError, applies, expand, load_grid_file, with_corruption
from tests.conftest import TINY_STREAM

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ray_local():
    import ray  # the [sweep] extra; the README setup installs it

    connect(None, 2)  # a local instance, 2 CPUs (with the start-up retry the command has)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


def _json_last_line(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _sweep(capsys, bundle, out, *extra) -> dict:
    assert main(["sweep", "--bundle", str(bundle), "--out", str(out), "--quiet", "--json", *extra]) == 0
    return _json_last_line(capsys)


def test_a_2x2x2_grid_gives_the_figures_of_the_equivalent_replays(tiny_bundle, ray_local, tmp_path, capsys):
    # 2 methods × 2 learning rates × 2 trials = 8 cells, each one trial of one method
    res = _sweep(capsys, tiny_bundle, tmp_path / "sw", "--data", TINY_STREAM, "--methods", "lz-lsm,proxytta-fast",
                 "--lr", "1e-4,3e-3", "--trials", "2")
    assert res["cells"] == {"total": 8, "done": 8, "failed": 0, "computed": 8, "cached": 0}
    assert len(list((tmp_path / "sw" / "cells").glob("*.json"))) == 8
    by_lr = {r["setting"]["lr"]: r for r in res["results"]}
    assert set(by_lr) == {1e-4, 3e-3}
    for lr, r in by_lr.items():
        assert main(["replay", "--bundle", str(tiny_bundle), "--data", TINY_STREAM, "--methods",
                     "lz-lsm,proxytta-fast", "--lr", str(lr), "--trials", "2", "--threads", "1", "--quiet",
                     "--json"]) == 0
        rep = _json_last_line(capsys)
        assert (r["data"], r["frames"], r["trials"]) == (rep["data"], rep["frames"], rep["trials"])
        assert set(r["methods"]) == set(rep["methods"])
        for name, e in rep["methods"].items():
            for metric in METRICS:  # exactly: the same replay function, seeds and thread count
                assert r["methods"][name][metric] == e[metric], (lr, name, metric)
            assert r["methods"][name]["guard"] == e["guard"]
            assert r["methods"][name]["safety"] == e["safety"]  # what the guard and monitor did, cell = replay
            assert r["methods"][name]["latency_ms"]["median"] > 0
    # the learning rate reached the cells: the two settings differ
    assert by_lr[1e-4]["methods"]["lz-lsm"]["mae_mm"] != by_lr[3e-3]["methods"]["lz-lsm"]["mae_mm"]
    assert set(res["best"]) == {"lz-lsm", "proxytta-fast"}
    for name in ("report.md", "results.json", "mae_over_frames.png", "accuracy_vs_latency.png"):
        assert (tmp_path / "sw" / name).stat().st_size > 0, name
    # every report row says how much of the stream the method adapted, paused and undid
    report = (tmp_path / "sw" / "report.md").read_text()
    assert "| adapted | paused | undone | probes/act | lr× |" in report
    c = by_lr[1e-4]["methods"]["lz-lsm"]["safety"]
    assert f"| {c['adapted']} | {c['paused']} | {c['undone']} | {c['probes']}/{c['actions']} |" in report
    # a re-run with one more method computes only that method's cells
    res2 = _sweep(capsys, tiny_bundle, tmp_path / "sw", "--data", TINY_STREAM, "--methods",
                  "none,lz-lsm,proxytta-fast", "--lr", "1e-4,3e-3", "--trials", "2")
    assert res2["cells"] == {"total": 10, "done": 10, "failed": 0, "computed": 2, "cached": 8}  # none ignores lr


def test_a_killed_sweep_resumes_computing_only_the_missing_cells(tiny_bundle, ray_local, tmp_path, capsys):
    out = tmp_path / "sw"
    args = ["--bundle", str(tiny_bundle), "--out", str(out), "--data", TINY_STREAM, "--methods",
            "lz-lsm,proxytta-fast", "--w-sm", "0.4,0.8", "--trials", "2", "--quiet"]
    # a second driver on the same Ray instance (its bundle goes through the object store), killed mid-way
    proc = subprocess.Popen([sys.executable, "-m", "proxytta_edge.cli", "sweep", *args, "--address", ray_local],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    cells = out / "cells"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and not any(cells.glob("*.json")):
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    kept = {p.stem for p in cells.glob("*.json")}
    assert 0 < len(kept) < 8
    assert not list(cells.glob(".*.tmp"))  # written atomically: no half files
    for p in cells.glob("*.json"):
        json.loads(p.read_text())
    res = _sweep(capsys, tiny_bundle, out, *args[4:])
    assert res["cells"]["computed"] == 8 - len(kept) and res["cells"]["cached"] == len(kept)
    assert res["cells"]["done"] == 8
    assert {p.stem for p in cells.glob("*.json")} >= kept


def test_a_failing_cell_is_reported_retried_once_and_the_others_complete(tiny_bundle, ray_local, tmp_path, capsys):
    missing = f"folder:{tmp_path / 'no-such-recording'}"
    res = _sweep(capsys, tiny_bundle, tmp_path / "sw", "--data", f"{TINY_STREAM},{missing}", "--methods", "lz-lsm",
                 "--trials", "1")
    assert res["cells"]["total"] == 2 and res["cells"]["done"] == 1 and res["cells"]["failed"] == 1
    (fail,) = res["failed"]
    assert fail["data"] == missing and fail["attempts"] == 2
    assert "SourceError" in fail["error"] and "does not exist" in fail["error"]
    ok = [r for r in res["results"] if r["data"] == TINY_STREAM]
    assert ok and ok[0]["methods"]["lz-lsm"]["mae_mm"]["mean"] > 0
    assert "Failed cells" in (tmp_path / "sw" / "report.md").read_text()


def test_corruptions_are_url_encoded_query_additions():
    assert with_corruption("tum:/d/fr1", "fog:3") == "tum:/d/fr1?corrupt=fog:3"
    assert with_corruption(TINY_STREAM, "gaussian_noise:2") == TINY_STREAM + "&corrupt=gaussian_noise:2"
    assert with_corruption("folder:/a b?x=1", None) == "folder:/a b?x=1"
    with pytest.raises(GridError, match="already has corrupt="):
        with_corruption("tum:/d?corrupt=fog:1", "fog:3")


def test_swept_weights_reach_only_the_methods_that_use_them(tiny_bundle):
    from proxytta_edge.edge_runtime.bundle import load_bundle
    from proxytta_edge.sweeps.runner import base_methods

    bundle = load_bundle(tiny_bundle)
    table = base_methods(bundle, ["none", "lz", "lz-lsm", "proxytta-fast"])
    assert [p for p in ("lr", "w_sm", "w_proxy") if applies(p, table["lz"])] == ["lr"]
    assert applies("w_sm", table["lz-lsm"]) and not applies("w_proxy", table["lz-lsm"])
    assert not any(applies(p, table["none"]) for p in ("lr", "inner_iter", "w_z"))
    grid = Grid(str(tiny_bundle), ["synthetic:indoor?frames=2"], list(table), trials=2,
                values={"w_proxy": [0.2, 0.4], "corruptions": ["none", "fog:3"]})
    cells, index = expand(grid, table, "h")
    # 2 streams (plain, fog) × 2 trials × (none, lz, lz-lsm once each + proxytta-fast twice)
    assert len(cells) == 2 * 2 * 5
    assert len(index) == 2 * 2 * 4 and {c.data for c in cells} == {"synthetic:indoor?frames=2",
                                                                  "synthetic:indoor?frames=2&corrupt=fog:3"}
    assert {c.method["w_proxy"] for c in cells if c.method["name"] == "proxytta-fast"} == {0.2, 0.4}
    assert {c.method["w_proxy"] for c in cells if c.method["name"] == "lz-lsm"} == {0.0}


def test_grid_file_and_its_errors(tiny_bundle, tmp_path, capsys):
    from proxytta_edge.cmd_sweep import add_arguments, build_grid
    import argparse

    good = tmp_path / "grid.toml"
    good.write_text(f'bundle = "{tiny_bundle}"\ndata = ["{TINY_STREAM}"]\nmethods = ["lz-lsm"]\ntrials = 2\n'
                    '[grid]\nlr = [1e-4, 2e-4]\nmode = ["low-latency"]\n')
    p = argparse.ArgumentParser()
    add_arguments(p)
    grid = build_grid(p.parse_args(["--grid", str(good), "--out", "x", "--trials", "3"]))
    assert grid.data == [TINY_STREAM] and grid.methods == ["lz-lsm"] and grid.trials == 3  # the option wins
    assert grid.values == {"lr": [1e-4, 2e-4], "mode": ["low-latency"]} and grid.swept() == ["lr"]
    for text, msg in [('[grid]\nlearning_rate = [1]\n', "unknown key 'learning_rate'"),
                      ('[grid]\nlr = 0.1\n', "must be a non-empty list"),
                      ('trials = "3"\n', "'trials' must be an integer"),
                      ('colour = 1\n', "unknown key 'colour'")]:
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(GridError, match=msg):
            load_grid_file(bad)
    assert main(["sweep", "--out", str(tmp_path / "o"), "--bundle", str(tiny_bundle), "--corruptions", "fog"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "NAME:SEVERITY" in err[0]
    assert main(["sweep", "--out", str(tmp_path / "o"), "--bundle", str(tiny_bundle), "--lr", "fast"]) == 1
    assert "'fast' is not a number" in capsys.readouterr().err


def test_a_worker_reads_a_stream_once_for_all_its_cells_and_replays_the_same(tiny_bundle):
    """The cells of one stream and trial share the decoded, sparse-sampled frames in their worker (an LRU of two
    streams); a replay through that cache gives the figures of one that reads the stream itself."""
    import argparse

    import numpy as np

    from proxytta_edge.defaults import engine_factory
    from proxytta_edge.edge_runtime.bundle import load_bundle
    from proxytta_edge.edge_runtime.methods import methods_from_manifest
    from proxytta_edge.edge_runtime.replay import replay
    from proxytta_edge.sweeps import cell

    cell._FRAMES.clear()
    open_stream = cell.cached_stream(4)
    a = open_stream(TINY_STREAM, size="48x64", trial=0)
    assert open_stream(TINY_STREAM, size="48x64", trial=0) is a and len(a) == 4 and len(cell._FRAMES) == 1
    b = open_stream(TINY_STREAM, size="48x64", trial=1)  # another trial: its own sparse points
    assert b is not a and not np.array_equal(a[0].sparse, b[0].sparse)
    open_stream(TINY_STREAM, size="48x64", trial=2)
    assert len(cell._FRAMES) == 2 and open_stream(TINY_STREAM, size="48x64", trial=0) is not a  # trial 0 left

    bundle = load_bundle(tiny_bundle)
    spec = methods_from_manifest(bundle.presets)["lz"]
    ns = argparse.Namespace(mode="adapt-then-predict", providers=None, threads=1, budget_ms=None, precision="fp32")
    kw = dict(trials=2, trial_ids=[1], height=bundle.height, width=bundle.width, profile=bundle.profile,
              progress=False, max_frames=4)
    plain = replay(TINY_STREAM, [spec], engine_factory(bundle, ns), **kw)
    cached = replay(TINY_STREAM, [spec], engine_factory(bundle, ns), open_stream=cell.cached_stream(4), **kw)
    assert [r["mae_mm"] for r in cached.rows] == [r["mae_mm"] for r in plain.rows] and len(plain.rows) == 4


def test_a_cell_key_changes_with_the_kit_the_settings_the_threads_and_the_recording(tmp_path, monkeypatch):
    """A stored cell is reused only when everything its figures come from is the same: the kit's code (a copy of
    its sources with one engine line changed gives another key), the guard and monitor settings, the threads,
    and what is on disk under the stream's path (a relative and an absolute path to it are one stream)."""
    import shutil

    from proxytta_edge.adapters.frame import Frame  # noqa: F401  (the recording below is written by the kit)
    from proxytta_edge.adapters.recording import RecordingWriter
    from proxytta_edge.adapters import open_source
    from proxytta_edge.edge_runtime.methods import get_method
    from proxytta_edge.sweeps.grid import CELL_FORMAT, cell_key, kit_fingerprint, sweep_context

    assert CELL_FORMAT >= 2
    repo = Path(__file__).resolve().parents[1]
    kit = tmp_path / "kit"
    for rel in ("adapters", "edge_runtime", "sweeps", "proxytta"):
        shutil.copytree(repo / rel, kit / rel, ignore=shutil.ignore_patterns("__pycache__"))
    before = kit_fingerprint(kit)
    engine = kit / "edge_runtime" / "engine.py"
    engine.write_text(engine.read_text() + "\n# a change of the engine\n")
    assert kit_fingerprint(kit)["code"] != before["code"] and kit_fingerprint(kit)["version"] == before["version"]

    rec = tmp_path / "data" / "rec"
    with RecordingWriter(rec, sensor_meta={}) as w:
        for f in list(open_source(TINY_STREAM))[:2]:
            w.write(f)
    spec = get_method("lz")
    ctx = sweep_context(1)

    def key(data: str = f"folder:{rec}", context=ctx) -> str:
        return cell_key("h", data, spec, "adapt-then-predict", 0, None, context)

    k0 = key()
    assert key(context={**ctx, "kit": {**ctx["kit"], "code": kit_fingerprint(kit)["code"]}}) != k0
    assert key(context={**ctx, "guard": {**ctx["guard"], "window": ctx["guard"]["window"] + 1}}) != k0
    assert key(context={**ctx, "monitor": {**ctx["monitor"], "every": 0}}) != k0
    assert key(context=sweep_context(2)) != k0
    monkeypatch.chdir(tmp_path)
    assert key("folder:data/rec") == k0  # the folder it means, not the text typed
    with RecordingWriter(rec, sensor_meta={}, append=True) as w:  # the same path, another recording
        w.write(open_source(TINY_STREAM)[2])
    assert key() != k0
