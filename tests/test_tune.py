"""`proxytta tune` on a small sweep (local Ray, 2 CPUs): the presets it writes, as a file or a new bundle, are the
sweep's best settings on the chosen streams, and `replay` then uses them (its figures equal the chosen cells');
bad preset files are refused in one line."""
import json

import pytest

from proxytta_edge.edge_runtime.bundle import load_bundle
from proxytta_edge.edge_runtime.presets import PresetError, load_presets
from proxytta_edge.cli import main
from proxytta_edge.sweeps.runner import connect
from tests.conftest import TINY_STREAM

OTHER = TINY_STREAM.replace("seed=5", "seed=6")
ONE_TRIAL = ("--min-trials", "1")  # the fixture's sweep runs one trial per cell to stay fast


@pytest.fixture(scope="module")
def sweep(tiny_bundle, tmp_path_factory):
    import ray  # the [sweep] extra; the README setup installs it

    out = tmp_path_factory.mktemp("sweep") / "sw"
    connect(None, 2)  # a local instance, 2 CPUs (with the start-up retry the command has)
    try:
        assert main(["sweep", "--bundle", str(tiny_bundle), "--out", str(out), "--data", f"{TINY_STREAM},{OTHER}",
                     "--methods", "none,proxytta-fast", "--lr", "1e-4,3e-3", "--trials", "1", "--quiet"]) == 0
    finally:
        ray.shutdown()
    return out, json.loads((out / "results.json").read_text())


def _mae(results: dict, data: str, lr: float) -> float:
    (r,) = [r for r in results["results"] if r["data"] == data and r["setting"]["lr"] == lr]
    return r["methods"]["proxytta-fast"]["mae_mm"]["mean"]


def _replay_mae(capsys, *args) -> float:
    assert main(["replay", "--data", TINY_STREAM, "--methods", "proxytta-fast", "--trials", "1", "--threads", "1",
                 "--quiet", "--json", *args]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])["methods"]["proxytta-fast"]["mae_mm"]["mean"]


def test_tune_writes_a_preset_file_that_replay_uses(sweep, tiny_bundle, tmp_path, capsys):
    out, results = sweep
    best_lr = min((1e-4, 3e-3), key=lambda lr: _mae(results, TINY_STREAM, lr))
    path = tmp_path / "presets.json"
    assert main(["tune", "--sweep", str(out), *ONE_TRIAL, "--presets", str(path), "--streams", TINY_STREAM]) == 0
    presets = load_presets(path)
    assert set(presets) == {"proxytta-fast"}  # none has nothing to tune
    assert presets["proxytta-fast"].lr == best_lr
    chosen = json.loads(path.read_text())["chosen"]["proxytta-fast"]
    assert chosen["streams"] == [TINY_STREAM] and chosen["metric"] == "mae_mm"
    assert chosen["value"] == _mae(results, TINY_STREAM, best_lr)
    # replay with the file gives the chosen cell's figure exactly, and not the bundle preset's (lr 2e-4)
    with_presets = _replay_mae(capsys, "--bundle", str(tiny_bundle), "--presets", str(path))
    assert with_presets == _mae(results, TINY_STREAM, best_lr)
    assert _replay_mae(capsys, "--bundle", str(tiny_bundle)) != with_presets


def test_tune_chooses_by_the_mean_over_the_validation_streams(sweep, tmp_path):
    out, results = sweep
    mean = {lr: (_mae(results, TINY_STREAM, lr) + _mae(results, OTHER, lr)) / 2 for lr in (1e-4, 3e-3)}
    path = tmp_path / "p.json"
    assert main(["tune", "--sweep", str(out), *ONE_TRIAL, "--presets", str(path)]) == 0  # default: every stream of the sweep
    assert load_presets(path)["proxytta-fast"].lr == min(mean, key=mean.get)
    chosen = json.loads(path.read_text())["chosen"]["proxytta-fast"]
    assert sorted(chosen["streams"]) == sorted([TINY_STREAM, OTHER])
    assert chosen["value"] == pytest.approx(min(mean.values()), rel=1e-12)


def test_tune_writes_a_new_bundle_with_its_presets_and_hashes(sweep, tiny_bundle, tmp_path, capsys):
    out, results = sweep
    new = tmp_path / "tuned"
    assert main(["tune", "--sweep", str(out), *ONE_TRIAL, "--out", str(new), "--streams", OTHER]) == 0
    best_lr = min((1e-4, 3e-3), key=lambda lr: _mae(results, OTHER, lr))
    bundle = load_bundle(new)  # every listed file present with its sha256
    assert bundle.presets["proxytta-fast"]["lr"] == best_lr
    assert bundle.manifest["presets_chosen"]["proxytta-fast"]["streams"] == [OTHER]
    src = load_bundle(tiny_bundle)
    assert bundle.manifest["files"] == src.manifest["files"] and src.presets["proxytta-fast"]["lr"] == 2e-4
    assert _replay_mae(capsys, "--bundle", str(new)) == _mae(results, TINY_STREAM, best_lr)
    assert main(["info", str(new)]) == 0  # info says which stream chose each preset
    info = capsys.readouterr().out
    assert "presets chosen by a sweep" in info and f"lr {best_lr:g}: mae_mm" in info and f"on {OTHER}" in info
    # never over an existing folder; an unknown validation stream is named
    assert main(["tune", "--sweep", str(out), *ONE_TRIAL, "--out", str(new)]) == 1
    assert "already exists" in capsys.readouterr().err
    assert main(["tune", "--sweep", str(out), *ONE_TRIAL, "--presets", str(tmp_path / "x.json"), "--streams", "tum:/x"]) == 1
    assert "'tum:/x' is not a stream of the sweep" in capsys.readouterr().err


def test_a_re_export_keeps_the_tuned_presets_of_the_same_weights(sweep, tiny_bundle, tmp_path, capsys):
    """`export --presets-from` carries a tuned bundle's presets and their record into a new export of the very
    weights (graph forms change between kit versions, the model's best settings do not); other weights are refused."""
    out, _ = sweep
    tuned = tmp_path / "tuned"
    assert main(["tune", "--sweep", str(out), *ONE_TRIAL, "--out", str(tuned), "--streams", OTHER]) == 0
    chosen = load_bundle(tuned).manifest["presets_chosen"]
    model_dir = tiny_bundle.parent / "model"
    again = tmp_path / "again"
    assert main(["export", "--model", str(model_dir), "--height", "48", "--width", "64", "--out", str(again),
                 "--variant", "fast", "--parity", TINY_STREAM, "--presets-from", str(tuned), "--quiet"]) == 0
    m = load_bundle(again).manifest
    assert m["presets"]["proxytta-fast"] == load_bundle(tuned).manifest["presets"]["proxytta-fast"]
    assert m["presets_chosen"]["proxytta-fast"]["value"] == chosen["proxytta-fast"]["value"]
    assert m["presets_chosen"]["proxytta-fast"]["carried_from"] == str(tuned)
    from proxytta_edge.export.model import save_model
    from tests.conftest import tiny_model

    save_model(*tiny_model(seed=1), tmp_path / "other")
    capsys.readouterr()
    assert main(["export", "--model", str(tmp_path / "other"), "--height", "48", "--width", "64", "--out",
                 str(tmp_path / "x"), "--variant", "fast", "--parity", TINY_STREAM, "--presets-from", str(tuned),
                 "--quiet"]) == 1
    assert "exported from other weights" in capsys.readouterr().err and not (tmp_path / "x").exists()


@pytest.mark.parametrize("doc,msg", [
    ({"schema": "other/1", "presets": {}}, "schema is 'other/1'"),
    ({"schema": "proxytta-presets/1", "presets": {"lz": {"name": "lz", "updates": "adapter", "bn": "running",
                                                          "learning_rate": 1}}}, "unknown field(s) learning_rate"),
    ({"schema": "proxytta-presets/1", "presets": {"lz": {"name": "lz-lsm", "updates": "adapter", "bn": "running"}}},
     "field 'name' is 'lz-lsm', expected 'lz'"),
    ({"schema": "proxytta-presets/1", "presets": {"lz": {"name": "lz", "updates": "adapter", "bn": "running",
                                                          "lr": "fast"}}}, "field 'lr' must be a number"),
    ({"schema": "proxytta-presets/1", "presets": {"lz": {"name": "lz", "bn": "running"}}}, "updates missing"),
])
def test_bad_preset_files_are_refused_in_one_line(tiny_bundle, tmp_path, capsys, doc, msg):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(PresetError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        load_presets(path)
    assert main(["replay", "--bundle", str(tiny_bundle), "--presets", str(path), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0]


def test_tune_refuses_a_sweep_with_fewer_than_three_trials(sweep, tmp_path, capsys):
    out, _ = sweep
    assert main(["tune", "--sweep", str(out), "--presets", str(tmp_path / "p.json")]) == 1
    err = capsys.readouterr().err
    assert "1 trial(s) per cell" in err and "at least 3" in err and not (tmp_path / "p.json").exists()


def _row(lr, value, std, streams=("a", "b")):
    return {"setting": {"lr": lr}, "spec": {}, "value": value, "latency_ms": 1.0, "complete": True,
            "streams": list(streams), "per_stream": {d: {"mae_mm": {"mean": value, "std": std}} for d in streams}}


def test_tune_keeps_the_paper_default_when_cells_tie():
    """Cells whose differences are within the trials' spread: the paper's default stays, and the margins that
    say so are reported; a winner clearly beyond the spread replaces it."""
    from proxytta_edge.sweeps.tune import decide

    default, none = _row(2e-4, 50.10, 0.2), _row(0.0, 50.3, 0.2)
    tie = [_row(2e-5, 50.00, 0.2), default, _row(1e-4, 50.05, 0.2)]
    d = decide(tie, default, none)
    assert d["chosen"] is default and d["kept_default"] and d["winner"]["setting"] == {"lr": 2e-5}
    assert d["over_runner_up"]["value"] == pytest.approx(0.05) and d["over_runner_up"]["spread"] == pytest.approx(0.2 * 2 ** 0.5)
    assert d["over_none"]["value"] == pytest.approx(0.2)  # the chosen (default) against none
    clear = [_row(2e-5, 48.0, 0.2), default]
    d = decide(clear, default, none)
    assert d["chosen"]["setting"] == {"lr": 2e-5} and not d["kept_default"]
    assert d["over_none"]["value"] == pytest.approx(2.3) and d["over_runner_up"]["value"] == pytest.approx(2.1)
    d = decide(tie, None, None)  # the default was not swept: the lowest wins, no margin over none
    assert d["chosen"]["setting"] == {"lr": 2e-5} and d["over_none"] is None and d["default_setting"] is None
