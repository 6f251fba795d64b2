"""Training configs: the shipped presets are config files that a wheel carries; a bad file, an unknown key or an
unreadable source is a one-line error before any work; flags override the file's keys."""
from pathlib import Path

import pytest

from proxytta_edge.adapters.errors import KitError
from proxytta_edge.cli import main
from proxytta_edge.export.train import PRESETS
from proxytta_edge.export.train_config import as_toml, from_dict, load_config, preset_names, preset_path

TINY = """
name = "t"
size = [48, 64]
crop = false
train = ["synthetic:indoor?frames=8&seed=1&size=48x64&sparse=uniform:0.02"]
val = ["synthetic:indoor?frames=2&seed=99&size=48x64&sparse=uniform:0.02"]
batch = 2
[stage0]
epochs = 1
steps_per_epoch = 2
[stage_a]
epochs = 1
steps_per_epoch = 1
[stage_b]
epochs = 1
steps_per_epoch = 1
[model]
width = 8
proxy_hidden = 16
proxy_out = 16
"""


def test_every_preset_is_a_config_file_that_round_trips():
    import tomllib

    assert set(preset_names()) == set(PRESETS) and "default" in PRESETS and "tiny" in PRESETS
    for name, preset in PRESETS.items():
        assert preset.name == name
        assert from_dict(tomllib.loads(as_toml(preset)), name)[0] == preset  # --print-config gives the same recipe


def test_presets_are_package_data():
    """A non-editable install finds the presets: pyproject ships export/presets/*.toml with the package."""
    import tomllib

    root = Path(__file__).resolve().parents[1]
    data = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert "presets/*.toml" in data["proxytta_edge.export"]
    assert preset_path("default").parent == root / "export" / "presets"


@pytest.mark.parametrize("change,message", [
    ({"batchh": 3}, "unknown key(s) batchh"),
    ({"stage0": {"epochs": 1, "lrr": 1}}, "[stage0] unknown key(s) lrr"),
    ({"model": {"widht": 8}}, "[model] unknown key(s) widht"),
    ({"run": {"device": "tpu"}}, "run.device 'tpu' is not one of"),
    ({"batch": "eight"}, "batch = 'eight': expected an integer"),
    ({"crop": [1]}, "crop = [1]: expected [HEIGHT, WIDTH]"),
    ({"stages": ["a", "c"]}, "expected a list of stages"),
    ({"stages": ["a", "b"]}, "skip stage 0, so they need init"),
    ({"train": [{"uri": "synthetic:indoor?frames=4", "weight": -1}]}, "train[0].weight = -1: expected a positive"),
    ({"train": [{"uri": "synthetic:indoor?frames=4", "weight": 1}, "synthetic:indoor?frames=4"]},
     "give every source a weight, or none"),
    ({"val": [{"uri": "synthetic:indoor?frames=4", "weight": 1}]}, "[val[0]] unknown key(s) weight"),
    ({"loss": "l3"}, "loss 'l3' is not one of"),
    ({"model": {"arch": "nosuch"}}, "unknown arch 'nosuch'"),
    ({"init": "no/such/model"}, "is not a model folder"),
])
def test_bad_config_is_one_line_error_naming_file_and_key(change, message):
    import tomllib

    data = {**tomllib.loads(TINY), **change}
    with pytest.raises(KitError) as err:
        from_dict(data, "my.toml")
    assert message in str(err.value) and str(err.value).startswith("my.toml") and "\n" not in str(err.value)


def test_unparsable_file_is_one_line_error(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("batch = = 2\n")
    with pytest.raises(KitError, match="bad.toml: not valid TOML"):
        load_config(path)


def test_cli_refuses_an_unreadable_source_before_any_work(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text(TINY.replace('train = ["synthetic', f'train = ["folder:{tmp_path}/nothing-here", "synthetic'))
    assert main(["train", "--config", str(cfg), "--out", str(tmp_path / "m"), "--no-card"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("proxytta train: error:") and "train[0]" in err and "nothing-here" in err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "m").exists()  # nothing written
    assert main(["train", "--config", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "m")]) == 1
    assert "no such config file" in capsys.readouterr().err


def test_flags_override_the_config(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text(TINY)
    assert main(["train", "--config", str(cfg), "--out", str(tmp_path / "m"), "--print-config", "--batch", "6",
                 "--steps", "0=7,b=3", "--lr", "0.01", "--crop", "32x48", "--augment", "full", "--arch", "msgchn",
                 "--train", "synthetic:indoor?frames=3", "--device", "cpu", "--workers", "2"]) == 0
    import tomllib

    d = tomllib.loads(capsys.readouterr().out)
    assert d["batch"] == 6 and d["crop"] == [32, 48] and d["augment"] is True and d["photometric"] is False
    assert d["stage0"]["steps_per_epoch"] == 7 and d["stage_b"]["steps_per_epoch"] == 3
    assert d["stage_a"]["steps_per_epoch"] == 1 and d["stage_a"]["lr"] == 0.01
    assert d["model"]["arch"] == "msgchn" and d["model"]["width"] == 8
    assert d["train"] == ["synthetic:indoor?frames=3"] and d["run"]["workers"] == 2
    assert main(["train", "--config", str(cfg), "--out", str(tmp_path / "m"), "--steps", "c=3"]) == 1
    assert "--steps 'c=3'" in capsys.readouterr().err


def test_weighted_sources_draw_their_share(tmp_path):
    """weight = each source's share of the samples, whatever its frame count."""
    import numpy as np

    from proxytta_edge.export.train_data import LazyFrames, draw_indices

    store = LazyFrames(["a", "b"], [90, 10])
    idx = draw_indices(np.random.default_rng(0), 20000, store, (0.5, 0.5))
    share_b = float(np.mean(idx >= 90))
    assert abs(share_b - 0.5) < 0.02 and idx.max() < 100
    assert abs(float(np.mean(draw_indices(np.random.default_rng(0), 20000, store, None) >= 90)) - 0.1) < 0.02
