"""Replay evaluation: metrics by hand, the command's JSON and report, onnx vs torch backends."""
import json
import math

import numpy as np
import pytest

from proxytta_edge.edge_runtime.metrics import depth_metrics, mean_metrics
from proxytta_edge.cli import main
from tests.conftest import TINY_STREAM


def test_metrics_against_a_hand_computed_case():
    gt = np.array([[1.0, 2.0], [0.0, 8.0]], np.float32)  # 0 invalid, 8 m outside the indoor range
    pred = np.array([[1.5, 1.0], [3.0, 1.0]], np.float32)
    m = depth_metrics(pred, gt, 0.2, 5.0)
    assert m["pixels"] == 2
    assert m["mae_mm"] == pytest.approx((500 + 1000) / 2)
    assert m["rmse_mm"] == pytest.approx(math.sqrt((0.25 + 1.0) / 2) * 1000)
    inv = [abs(1 / 1.5 - 1 / 1.0), abs(1 / 1.0 - 1 / 2.0)]
    assert m["imae_1km"] == pytest.approx(np.mean(inv) * 1000)
    assert m["irmse_1km"] == pytest.approx(math.sqrt(np.mean(np.square(inv))) * 1000)
    assert depth_metrics(pred, np.zeros_like(gt), 0.2, 5.0) is None
    assert mean_metrics([m, None, m])["mae_mm"] == pytest.approx(750)


def test_bottom_crop_evaluates_only_the_lower_rows():
    gt = np.full((4, 2), 10.0, np.float32)
    pred = gt.copy()
    pred[:2] = 20.0  # wrong only in the top rows, which the crop drops
    assert depth_metrics(pred, gt, 0.0, 80.0, bottom_crop=2)["mae_mm"] == 0.0


def _replay(capsys, *args):
    assert main(["replay", *args, "--quiet", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    return out, json.loads(out[-1])


def test_replay_command_json_table_and_report(tiny_bundle, tmp_path, capsys):
    report = tmp_path / "report"
    lines, res = _replay(capsys, "--bundle", str(tiny_bundle), "--data", TINY_STREAM, "--trials", "2",
                         "--methods", "none,lz-lsm,proxytta-fast", "--report", str(report))
    assert res["frames"] == 6 and res["trials"] == 2 and res["data"] == TINY_STREAM
    assert set(res["methods"]) == {"none", "lz-lsm", "proxytta-fast"}
    for entry in res["methods"].values():
        for k in ("mae_mm", "rmse_mm", "imae_1km", "irmse_1km"):
            assert entry[k]["mean"] > 0 and entry[k]["std"] >= 0
        assert entry["latency_ms"]["p95"] >= entry["latency_ms"]["median"] > 0
    assert res["methods"]["none"]["mae_mm"]["std"] > 0  # trials differ by the sparse sampler's seed
    assert any(line.startswith("proxytta-fast") for line in lines)  # the table
    for name in ("report.md", "results.json", "frames.csv", "error_over_frames.png", "panel.png"):
        assert (report / name).stat().st_size > 0, name
    rows = (report / "frames.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * 2 * 6  # methods × trials × frames
    for name, entry in res["methods"].items():  # what the guard and monitor did, per method, beside the accuracy
        c = entry["safety"]
        assert c["frames"] == 12 and c["final_lr_scale"] == 1.0 and not c["mostly_paused"] and not c["mostly_undone"]
        assert c["adapted"] == (0 if name == "none" else 12) and c["paused"] == c["undone"] == c["actions"] == 0
        assert "guard" in entry  # the older key stays
    head = next(line for line in lines if line.startswith("method"))
    assert all(col in head for col in ("adapted", "paused", "undone", "probes/act", "lr×"))


def test_torch_backend_agrees_with_onnx_within_one_percent(tiny_bundle, tmp_path, capsys):
    model_dir = tiny_bundle.parent / "model"  # the weights the bundle was exported from (conftest)
    common = ["--bundle", str(tiny_bundle), "--data", TINY_STREAM, "--trials", "1", "--methods",
              "none,lz-lsm,proxytta-fast,proxytta", "--lr", "0.1"]  # a learning rate that moves the weights
    _, onnx_res = _replay(capsys, *common)
    _, torch_res = _replay(capsys, *common, "--backend", "torch", "--model", str(model_dir))
    none = onnx_res["methods"]["none"]["mae_mm"]["mean"]
    for name, e in onnx_res["methods"].items():
        a, b = e["mae_mm"]["mean"], torch_res["methods"][name]["mae_mm"]["mean"]
        assert abs(a - b) / b < 0.01, (name, a, b)
        if name != "none":  # adaptation moved the prediction (1-40 % here), so agreeing means something
            assert abs(a - none) / none > 0.005 and abs(a - b) < 0.2 * abs(a - none), (name, a, b, none)


def test_torch_only_methods_run_on_the_torch_backend(tiny_bundle, tmp_path, capsys):
    model_dir = tiny_bundle.parent / "model"  # the weights the bundle was exported from (conftest)
    _, res = _replay(capsys, "--bundle", str(tiny_bundle), "--data", TINY_STREAM.replace("frames=6", "frames=2"),
                     "--trials", "1", "--methods", "bn-adapt,cotta", "--backend", "torch",
                     "--model", str(model_dir))
    assert set(res["methods"]) == {"bn-adapt", "cotta"}


def test_replay_refuses_unknown_method_in_one_line(tiny_bundle, capsys):
    assert main(["replay", "--bundle", str(tiny_bundle), "--data", TINY_STREAM, "--methods", "tent"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown method 'tent'" in err[0]


SHORT = TINY_STREAM.replace("frames=6", "frames=3")


def test_replay_corruptions_report_mce_mrr_beside_the_fill_baselines(tiny_bundle, tmp_path, capsys):
    import csv

    report = tmp_path / "report"
    lines, res = _replay(capsys, "--bundle", str(tiny_bundle), "--data", SHORT, "--trials", "1",
                         "--methods", "none,nearest,linear,lz-lsm", "--corruptions", "fog:3,gaussian_noise:2",
                         "--report", str(report))
    assert list(res["methods"]) == ["none", "nearest", "linear", "lz-lsm"]  # the clean run, its documented shape
    assert res["methods"]["none"]["mae_mm"]["mean"] > 0
    assert set(res["corruptions"]) == {"fog:3", "gaussian_noise:2"}
    fog = res["corruptions"]["fog:3"]
    assert fog["corrupt"] == "fog:3" and fog["frames"] == 3
    rob = res["robustness"]
    assert rob["reference"] == "none" and rob["corruptions"] == ["fog:3", "gaussian_noise:2"]
    assert rob["methods"]["none"]["mce"] == pytest.approx(100.0)
    for fill in ("nearest", "linear"):  # the sparse input is a separate sensor's: fills do not see the image
        assert rob["methods"][fill]["mrr"] == pytest.approx(100.0)
        for c in rob["corruptions"]:
            ce = res["corruptions"][c]["methods"][fill]["mae_mm"]["mean"] / \
                res["corruptions"][c]["methods"]["none"]["mae_mm"]["mean"] * 100
            assert rob["methods"][fill]["ce"][c] == pytest.approx(ce)
    assert any("mCE" in line for line in lines) and any(line.startswith("nearest") for line in lines)
    assert "mCE" in (report / "report.md").read_text()
    with open(report / "frames.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 * 4 * 3  # conditions × methods × frames
    assert {r["corruption"] for r in rows} == {"clean", "fog:3", "gaussian_noise:2"}
    # the corrupted image reaches the method: ℓsm's edge weights come from it
    sm = {(r["corruption"], r["frame"]): r["loss_sm"] for r in rows if r["method"] == "lz-lsm"}
    assert all(sm[("fog:3", f)] != sm[("clean", f)] for f in ("0", "1", "2"))
    # the baseline row is the fill itself, scored like the network
    from proxytta_edge.adapters import open_source
    from proxytta_edge.edge_runtime.baselines import nearest_fill
    from proxytta_edge.edge_runtime.metrics import depth_metrics

    frame = open_source(SHORT, size="48x64", trial=0)[1]
    row = next(r for r in rows if r["method"] == "nearest" and r["corruption"] == "clean" and r["frame"] == "1")
    assert float(row["mae_mm"]) == pytest.approx(depth_metrics(nearest_fill(frame.sparse), frame.gt, 0.2, 5.0)["mae_mm"])
    # no model folder for the tiny bundle: the embedding figure says why it is absent
    assert "Proxy-embedding figure not drawn" in (report / "report.md").read_text()


@pytest.mark.parametrize("args, message", [
    (["--methods", "lz-lsm", "--corruptions", "fog:3"], "must include 'none'"),
    (["--methods", "none", "--corruptions", "fog:9"], "severity 1-5"),
    (["--methods", "none", "--corruptions", "smog:2"], "unknown corruption 'smog'"),
    (["--methods", "none", "--corrupt-sparse"], "give --corruptions"),
])
def test_replay_refuses_bad_corruption_options_in_one_line(tiny_bundle, capsys, args, message):
    assert main(["replay", "--bundle", str(tiny_bundle), "--data", SHORT, "--quiet", *args]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_robustness_by_hand():
    from proxytta_edge.edge_runtime.replay import robustness

    def mae(x):
        return {"mae_mm": {"mean": x, "std": 0.0}}

    clean = {"none": mae(50.0), "tta": mae(45.0)}
    corrupted = {"fog:3": {"none": mae(100.0), "tta": mae(80.0)}, "dark:3": {"none": mae(60.0), "tta": mae(66.0)}}
    rob = robustness(clean, corrupted)
    t = rob["methods"]["tta"]
    assert t["ce"] == pytest.approx({"fog:3": 80.0, "dark:3": 110.0})
    assert t["mce"] == pytest.approx(95.0)
    assert t["rr"] == pytest.approx({"fog:3": 100 * 45 / 80, "dark:3": 100 * 45 / 66})
    assert t["mrr"] == pytest.approx((100 * 45 / 80 + 100 * 45 / 66) / 2)
    assert t["mean_corrupted"] == pytest.approx(73.0)
    assert rob["methods"]["none"]["mce"] == pytest.approx(100.0)
    with pytest.raises(ValueError, match="reference"):
        robustness({"tta": mae(1.0)}, {"fog:3": {"tta": mae(2.0)}})


def test_monitor_faithfulness_by_hand():
    from proxytta_edge.edge_runtime.replay import monitor_faithfulness

    rows = []
    for f, (true, none, held, held_src) in enumerate([(40, 50, 42, 51), (60, 55, 61, 54), (50, 50, 52, 53), (70, 60, 69, 58)]):
        rows.append({"method": "none", "trial": 0, "frame": f, "mae_mm": none})
        rows.append({"method": "tta", "trial": 0, "frame": f, "mae_mm": true, "heldout_err_adapted_mm": held,
                     "heldout_err_source_mm": held_src, "heldout_points": 30})
    rows.append({"method": "tta", "trial": 0, "frame": 9, "mae_mm": 1.0})  # not a probe frame: not counted
    got = monitor_faithfulness(rows, "tta")
    assert got["probes"] == 4
    assert got["r_error"] == pytest.approx(np.corrcoef([42, 61, 52, 69], [40, 60, 50, 70])[0, 1])
    gain_held, gain_true = [42 - 51, 61 - 54, 52 - 53, 69 - 58], [40 - 50, 60 - 55, 0, 70 - 60]
    assert got["r_gain"] == pytest.approx(np.corrcoef(gain_held, gain_true)[0, 1])
    assert got["heldout_err_adapted_mm"] == pytest.approx(56.0)
    # signs (held-out, true): (-,-) (+,+) (-,0: undecided) (+,+): all three decided probes agree
    assert got["sign_agreement"] == 1.0 and got["actions"] == got["false_alarms"] == 0
    rows[1]["monitor_action"] = 1.0  # an action on frame 0, where the method was truly better: a false alarm
    rows[3]["monitor_action"] = 1.0  # and one on frame 1, where it was truly worse
    rows[1]["heldout_err_adapted_mm"] = 60  # now the held-out gain says worse on frame 0
    got = monitor_faithfulness(rows, "tta")
    assert got["sign_agreement"] == pytest.approx(2 / 3) and got["actions"] == 2 and got["false_alarms"] == 1
    assert monitor_faithfulness(rows, "none") is None


def test_safety_counts_and_the_mostly_paused_flag_by_hand():
    from proxytta_edge.edge_runtime.metrics import METRICS
    from proxytta_edge.edge_runtime.replay import ReplayResult, format_table, safety_counts, summarise

    rows = []
    for t in range(2):
        for f in range(10):
            paused = f >= 3  # paused from frame 3 on: 7 of 10 frames
            rows.append({"method": "tta", "trial": t, "frame": f, **dict.fromkeys(METRICS, 50.0), "ms_total": 1.0,
                         "steps": 0 if paused or f == 1 else 3, "skipped": "paused" if paused else "",
                         "events": {1: "frame-undone", 2: "monitor-reset"}.get(f, ""),
                         "heldout_points": 20.0, "lr_scale": 0.5 if t == 0 else 0.25} if f in (1, 2) else
                        {"method": "tta", "trial": t, "frame": f, **dict.fromkeys(METRICS, 50.0), "ms_total": 1.0,
                         "steps": 0 if paused else 3, "skipped": "paused" if paused else "", "events": "",
                         "lr_scale": 0.5 if t == 0 else 0.25})
    c = safety_counts(rows)
    assert c == {"frames": 20, "adapted": 4, "paused": 14, "undone": 2, "sparse_skipped": 0, "probes": 4,
                 "actions": 2, "final_lr_scale": 0.375, "mostly_paused": True, "mostly_undone": False}
    res = ReplayResult("x", 10, 2, summarise(rows, ["tta"]), rows)
    table = format_table(res)
    line = next(x for x in table.splitlines() if x.startswith("tta"))
    assert line.rstrip().endswith("!") and "paused or undone on most of the stream" in table
    assert "tta mostly did not" in table


def test_report_draws_the_proxy_embedding_figure_from_the_bundles_source_model(tiny_bundle, tmp_path, capsys):
    model_dir = tiny_bundle.parent / "model"  # the weights the bundle was exported from (conftest)
    report = tmp_path / "report"
    _replay(capsys, "--bundle", str(tiny_bundle), "--data", SHORT, "--trials", "1", "--methods", "none,proxytta-fast",
            "--model", str(model_dir), "--lr", "1e-2", "--report", str(report))
    emb = json.loads((report / "results.json").read_text())["embedding"]
    assert emb["method"] == "proxytta-fast" and emb["frame"] == 2 and emb["pixels"] == 48  # every pixel of the 6×8 map
    assert emb["cos_after"] != pytest.approx(emb["cos_before"], abs=1e-6)  # the adapted layer moved the vectors
    assert (report / "embeddings.png").stat().st_size > 10_000
    assert "t-SNE" in (report / "report.md").read_text()


def test_tsne_keeps_each_sets_points_apart_when_they_differ():
    from proxytta_edge.edge_runtime.report import tsne_2d

    g = np.random.default_rng(0)
    a = g.normal(size=(40, 8)) + np.eye(8)[0] * 6  # two well-separated directions
    b = g.normal(size=(40, 8)) - np.eye(8)[0] * 6
    pts = tsne_2d({"a": a, "b": b})
    assert pts["a"].shape == (40, 2) and pts["b"].shape == (40, 2)
    between = np.linalg.norm(pts["a"].mean(0) - pts["b"].mean(0))
    within = np.linalg.norm(pts["a"] - pts["a"].mean(0), axis=1).mean()
    assert between > 2 * within



def test_monitor_figures_reach_frames_csv_and_the_report(tiny_bundle, tmp_path, capsys):
    import csv

    from proxytta_edge.edge_runtime.monitor import AccuracyMonitor, MonitorConfig

    report = tmp_path / "report"
    _, res = _replay(capsys, "--bundle", str(tiny_bundle), "--data", TINY_STREAM.replace("frames=6", "frames=20"),
                     "--trials", "1", "--methods", "none,lz-lsm", "--report", str(report))
    with open(report / "frames.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["method"] == "lz-lsm"]
    probes = [r for r in rows if r["heldout_err_adapted_mm"]]
    expected = [k for k in range(20) if AccuracyMonitor(MonitorConfig()).is_probe(k)]
    assert len(expected) >= 3 and [int(r["frame"]) for r in probes] == expected  # the engine's probe frames
    for r in probes:
        assert float(r["heldout_err_adapted_mm"]) > 0 and float(r["heldout_err_source_mm"]) > 0
        assert float(r["heldout_points"]) > 0 and float(r["mae_mm"]) > 0  # beside the true error
    faith = res["methods"]["lz-lsm"]["monitor"]
    assert faith["probes"] == len(expected) and -1 <= faith["r_error"] <= 1
    assert "monitor" not in res["methods"]["none"]
    assert "Accuracy monitor" in (report / "report.md").read_text()
    assert (report / "monitor.png").stat().st_size > 10_000


def test_adaptation_lowers_mae_on_a_short_shifted_stream(capsys):
    """End to end, as a user runs it: the shipped bundle and presets on the built-in fogged sample, 12 frames. The
    sign is what is guarded (both adapting methods below `none`, the frames' own ground truth), not a tuned figure."""
    _, res = _replay(capsys, "--data", "synthetic:indoor?shift=fog&strength=0.6&frames=12&seed=2024",
                     "--methods", "none,lz-lsm,proxytta-fast", "--trials", "1", "--threads", "1")
    mae = {name: m["mae_mm"]["mean"] for name, m in res["methods"].items()}
    assert mae["lz-lsm"] < mae["none"] and mae["proxytta-fast"] < mae["none"], mae
