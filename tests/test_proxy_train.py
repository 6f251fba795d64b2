"""Stage b learns the mapping from null-image to real-image features: after a short stage b on a tiny network the
learned proxy h(g(e(I0, z))) predicts the real-image target far better than the trivial proxy g'(e(I0, z));
untrained heads do not. The cached-feature path learns too and resumes. `proxytta proxy-check` prints the
figures and says when heads are not fit."""
import json
from dataclasses import replace

import pytest
import torch

from proxytta_edge.export.model import load_model, save_model
from proxytta_edge.export.proxy import ProxyHeads
from proxytta_edge.export.proxy_check import gradient_ratio
from proxytta_edge.export.heads_retrain import train_heads_cached
from proxytta_edge.export.proxy_train import bank_frames, proxy_figures
from proxytta_edge.export.train import FrameBank, StageConfig, get_preset, train


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "m"
    # the tiny preset's stage b (4 steps, pinned bit-equal by test_train) is too short to learn: 2 x 40 steps here
    summary = train(replace(get_preset("tiny"), stage_b=StageConfig(2, 40, 3e-3)), out, progress=False)
    model, heads = load_model(out)
    # the source frames themselves: the tiny network does not generalise to others (what is tested is that stage b
    # learns the mapping; the shipped model's card reports held-out validation frames)
    frames = FrameBank(get_preset("tiny").train, progress=False)
    return out, model, heads, frames, summary


def test_trained_heads_beat_the_trivial_proxy_untrained_ones_do_not(tiny):
    out, model, heads, val, summary = tiny
    learned = proxy_figures(model, heads, bank_frames(val))
    assert learned["learned"] < 0.8 * learned["trivial"], learned  # the preset's stage b learns the mapping
    assert summary["proxy_val"]["proxy_loss"] > 0
    torch.manual_seed(0)
    fresh = ProxyHeads(model.proxy_channels, model.cfg.proxy_hidden, model.cfg.proxy_out)
    untrained = proxy_figures(model, fresh, bank_frames(val))
    assert untrained["gain"] < 0.2, untrained  # a fresh predictor is no better than the trivial proxy


def test_cached_stage_b_learns_and_resumes(tiny, tmp_path):
    _out, model, _heads, val, _s = tiny
    preset = replace(get_preset("tiny"), stage_b=StageConfig(2, 60, 3e-3))
    bank = FrameBank(preset.train, progress=False)
    rows = []
    heads, ema = train_heads_cached(model, preset, tmp_path / "h", bank, val, samples=32, pixels=64, vectors=256,
                                    log=rows.append)
    assert len(rows) == 2 and rows[-1]["val_proxy_gain"] > 0.2, rows
    assert ema["target_rel_change"] > 0
    fig = proxy_figures(model, heads, bank_frames(val))
    assert fig["learned"] == pytest.approx(rows[-1]["val_proxy_loss"], rel=1e-4)  # the vectors' figure is exact
    parts = sorted((tmp_path / "h" / "checkpoints" / "features").iterdir())
    stamp = [p.stat().st_mtime_ns for p in parts]
    again = []
    heads2, _ = train_heads_cached(model, preset, tmp_path / "h", bank, val, samples=32, pixels=64, vectors=256,
                                   log=again.append)
    assert again == []  # every epoch was done: nothing trains again
    assert [p.stat().st_mtime_ns for p in parts] == stamp  # and the cache was read, not rebuilt
    for k, v in heads.state_dict().items():
        torch.testing.assert_close(heads2.state_dict()[k], v)


def test_gradient_ratio_scales_with_w_proxy(tiny):
    _out, model, heads, val, _s = tiny
    frames = bank_frames(val)[:2]
    a = gradient_ratio(model, heads, frames, 1.0, 0.8, 0.4)
    b = gradient_ratio(model, heads, frames, 1.0, 0.8, 0.8)
    assert b["ratio"] == pytest.approx(2 * a["ratio"], rel=1e-4)
    assert a["w_proxy_equal"] == pytest.approx(0.4 / a["ratio"], rel=1e-6)
    assert -1 <= a["cosine"] <= 1 and a["gate_open"] == 1.0
    assert gradient_ratio(model, heads, frames, 1.0, 0.8, 0.4, proxy_cutoff=10.0)["gate_open"] == 0.0
    assert all(not p.requires_grad for p in model.adapter.parameters())  # handed back frozen


def test_proxy_check_cli_prints_the_figures_and_flags_untrained_heads(tiny, tmp_path, capsys):
    from proxytta_edge.cli import main

    out, model, heads, _val, _s = tiny
    uri = "synthetic:indoor?frames=3&seed=1&size=48x64&sparse=uniform:0.02"  # three of the source frames
    assert main(["proxy-check", "--model", str(out), "--data", uri, "--shifts", "misregistration:5,gamma:4",
                 "--grad-frames", "2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [r["stream"] for r in res["rows"]] == ["clean", "misregistration:5", "gamma:4"]
    assert res["rows"][0]["gain"] > 0.2
    assert res["gradient"]["w_proxy"] == 0.4 and res["gradient"]["ratio"] > 0
    torch.manual_seed(0)
    save_model(model, ProxyHeads(model.proxy_channels, model.cfg.proxy_hidden, model.cfg.proxy_out), tmp_path / "u")
    assert main(["proxy-check", "--model", str(tmp_path / "u"), "--data", uri, "--shifts", "gamma:4",
                 "--grad-frames", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert not res["fit"] and any("did not learn" in line for line in res["verdict"])
    assert main(["proxy-check", "--model", str(out), "--data", uri, "--shifts", "sunburn:3"]) == 1
    assert "unknown corruption 'sunburn'" in capsys.readouterr().err


def test_stage_b_batches_are_photometrically_augmented_where_the_preset_asks():
    """With the preset's photometric augmentation stage b's batches (what the target branch encodes; the null-image
    branch cannot see colour) carry stage 0's augmentation; without it the batch as drawn, the sparse input alike."""
    from proxytta_edge.export.train import stage_recipe
    from proxytta_edge.export.train_data import StepBatches

    base = get_preset("tiny")
    bank = FrameBank(base.train, progress=False)
    plain = StepBatches(bank, stage_recipe(base, 2, None, None, 1))
    photo = StepBatches(bank, stage_recipe(replace(base, photometric=True), 2, None, None, 1))
    assert not plain.recipe.photometric and photo.recipe.photometric
    (rgb0, sp0, _), (rgb1, sp1, _) = plain[5], photo[5]
    torch.testing.assert_close(sp0, sp1)
    assert (rgb1 - rgb0).abs().mean() > 0.01


def test_retrain_heads_tool_writes_heads_that_beat_the_trivial_proxy(tiny, tmp_path, capsys):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    try:
        import retrain_heads
    finally:
        sys.path.pop(0)
    out, model, _heads, _frames, _s = tiny
    dest = tmp_path / "h"
    assert retrain_heads.main(["--model", str(out), "--preset", "tiny", "--out", str(dest), "--epochs", "1",
                               "--steps", "60", "--lr", "3e-3", "--hidden", "48", "--cached", "32", "--vectors",
                               "256", "--val", get_preset("tiny").train[0]]) == 0
    summary = json.loads((dest / "heads_summary.json").read_text())
    assert summary["hidden"] == 48 and summary["proxy_val"]["gain"] > 0.2, summary["proxy_val"]
    assert not (dest / "model.safetensors").exists()  # the heads only: the backbone stays the model folder's
    assert json.loads((dest / "config.json").read_text())["proxy_hidden"] == 48


def test_retrain_heads_tool_without_the_cache_trains_stage_b_as_train_does(tiny, tmp_path):
    """The encoded-crops path of tools/retrain_heads.py runs train()'s own stage b (the same Stage, the same
    batches): 2 x 40 steps at 3e-3, as the tiny fixture's stage b, learn the mapping too."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    try:
        import retrain_heads
    finally:
        sys.path.pop(0)
    out, *_ = tiny
    dest = tmp_path / "h"
    assert retrain_heads.main(["--model", str(out), "--preset", "tiny", "--out", str(dest), "--epochs", "2",
                               "--steps", "40", "--lr", "3e-3", "--val", get_preset("tiny").train[0]]) == 0
    summary = json.loads((dest / "heads_summary.json").read_text())
    assert summary["stage_b"] == {"epochs": 2, "steps_per_epoch": 40, "lr": 3e-3}
    assert summary["proxy_val"]["gain"] > 0.2, summary["proxy_val"]
    assert (dest / "checkpoints" / "b.safetensors").is_file()  # resumable like train()'s stage b
