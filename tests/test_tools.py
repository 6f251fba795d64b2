"""The measurement scripts under tools/ (behind the figures of docs/PERFORMANCE.md, NETWORKS.md, SOURCES.md, SWEEPS.md)
run end to end on small inputs and print the figure they are for. Each imports only the kit's public functions."""
from __future__ import annotations

import ast
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT / "tools"
BUNDLE = ROOT / "bundles" / "default"
SMALL = "synthetic:indoor?frames=3&size=240x320&sparse=uniform:0.01&seed=3"
REAL = ROOT.parent / "shared" / "data" / "real"


@pytest.fixture(scope="module")
def tool():
    sys.path.insert(0, str(TOOLS))  # as `python tools/X.py` puts its own folder first
    yield lambda name: importlib.import_module(name)
    sys.path.remove(str(TOOLS))


def test_tools_import_only_public_names_of_the_kit():
    for path in sorted(TOOLS.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("proxytta_edge"):
                private = [a.name for a in node.names if a.name.startswith("_")]
                assert not private, f"{path.name} imports {private} from {node.module}"
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.attr.startswith("_") \
                    and not node.attr.startswith("__"):
                assert node.value.id not in ("bench", "bundle", "engine", "sparse", "synthetic"), \
                    f"{path.name}: {node.value.id}.{node.attr}"


def test_source_speed_prints_the_rate_and_the_sampler(tool, capsys):
    m = tool("source_speed")
    assert m.main(["--size", "48x64", "--frames", "3"]) == 0
    assert m.main(["--sampler", "uniform:0.01", "--size", "48x64", "--runs", "2"]) == 0
    out = capsys.readouterr().out
    assert "synthetic 48x64 shift=none:" in out and "frames/s" in out
    assert "uniform:0.01 at 48x64: median" in out and " 31 points" in out  # round(0.01 · 3072 valid pixels)


def test_ab_engines_same_bundle_twice_is_even():
    # its own process, as run: it puts onnxruntime on the process-wide pool for good (the engine's setting)
    done = subprocess.run([sys.executable, str(TOOLS / "ab_engines.py"), str(BUNDLE), str(BUNDLE), "--method", "none",
                           "--frames", "1", "--data", SMALL, "--threads", "1"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    out = done.stdout
    assert "B/A = " in out and "max relative depth difference B vs A over the frames: 0.00e+00" in out


def test_profile_graph_and_ab_graphs_on_the_predict_graph(tool, capsys):
    assert tool("profile_graph").main(["--bundle", str(BUNDLE), "--graph", "predict", "--runs", "1", "--threads", "1",
                                       "--data", SMALL, "--top", "3"]) == 0
    out = capsys.readouterr().out
    assert "median" in out and "Conv" in out and "%" in out
    predict = str(BUNDLE / "predict.onnx")
    assert tool("ab_graphs").main([predict, predict, "--bundle", str(BUNDLE), "--graph", "predict", "--runs", "2",
                                   "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert out.count("largest output difference 0.0e+00") == 2
    with pytest.raises(SystemExit):
        tool("ab_graphs").main([predict, "--bundle", str(BUNDLE), "--graph", "predict", "--opt-levels", "fast"])


def test_edge_agreement_scores_each_source(tool, capsys):
    assert tool("edge_agreement").main(["synthetic:indoor?frames=2&size=48x64"]) == 0
    score = float(capsys.readouterr().out.split()[0])
    assert 0.0 < score <= 1.0


@pytest.mark.skipif(not (REAL / "tum_fr1_desk").is_dir(), reason="../shared/data/real/tum_fr1_desk is absent")
def test_rgb_depth_offset_on_tum_desk(tool, capsys):
    assert tool("rgb_depth_offset").main([str(REAL / "tum_fr1_desk")]) == 0
    row = capsys.readouterr().out.splitlines()[-1].split()
    assert row[0] == "tum_fr1_desk" and row[1] == "9"
    assert 1.0 < float(row[3]) < 5.0  # mean shift px at 320 wide (2.4 when published)


def _side(median: float) -> dict:
    return {"total_ms": {"median": median, "mean": median * 1.05, "p95": median * 1.2},
            "stages_ms": {"encode": median / 4, "predict": median / 4, "adapt_step": median / 2}, "mae_mm": 40.0}


def test_bench_figure_draws_the_bench_json(tool, tmp_path, capsys):
    """The picture of a `bench --json` line (the shape edge_runtime/bench/runner.run_bench returns); a file that is not
    one is refused with its name."""
    row = {"reference": _side(300.0), "compiled": _side(200.0), "runtime": _side(100.0),
           "monitor": {"frame_ms": {"median": 104.0, "mean": 106.0, "p95": 130.0}}}
    plain = {k: v for k, v in row.items() if k != "monitor"}
    result = {"methods": {"proxytta-fast/adapt-then-predict": row, "none/adapt-then-predict": plain},
              "speedup": 3.0, "headline": "proxytta-fast/adapt-then-predict", "threads": 1}
    src = tmp_path / "bench.json"
    src.write_text("table lines first\n" + json.dumps(result) + "\n")
    out = tmp_path / "bench.png"
    assert tool("bench_figure").main([str(src), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    src.write_text("not json\n")
    with pytest.raises(SystemExit):
        tool("bench_figure").main([str(src), "--out", str(out)])
    assert "not the JSON line of `proxytta bench --json`" in capsys.readouterr().err


def test_recipe_probe_scores_a_short_run_against_nearest_fill(tool, capsys, tmp_path):
    from proxytta_edge.export.model import load_model

    target = "synthetic:indoor?frames=2&size=48x64&sparse=uniform:0.02&seed=5"
    assert tool("recipe_probe").main(["--preset", "tiny", "--steps", "2", "--loss", "l1", "--photometric",
                                      "--misalign", "1", "--targets", f"syn={target}",
                                      "--save", str(tmp_path / "m")]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert set(rows[0]["nearest_fill"]) == {"val0", "syn"}
    assert [r["step"] for r in rows[1:]] == [1, 2]
    assert all(r[k] > 0 for r in rows[1:] for k in ("val0", "val00", "syn", "syn0"))
    model, _ = load_model(tmp_path / "m")
    assert model.cfg.width == 8


def test_viewer_memory_measures_each_way_of_making_the_none_prediction(tool, tiny_bundle):
    m = tool("viewer_memory")
    for way in m.WAYS:
        line = m.measure(str(tiny_bundle), way, 1, 1)
        assert line.startswith(way) and " MB after 1 frames: " in line
