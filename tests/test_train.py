"""Source-domain stages: a short run lowers the loss, writes safetensors + JSON, and resumes."""
import json
import math

import pytest
import torch

from proxytta_edge.adapters.errors import KitError

from proxytta_edge.export.model import load_model
from proxytta_edge.export.train import get_preset, train


def test_tiny_training_run_lowers_loss_and_resumes(tmp_path, one_thread):
    preset = get_preset("tiny")
    summary = train(preset, tmp_path / "m", progress=False)
    log = [json.loads(line) for line in (tmp_path / "m" / "train_log.jsonl").read_text().splitlines()]
    stage0 = [r for r in log if r["stage"] == "0"]
    assert len(stage0) == preset.stage0.epochs
    assert stage0[-1]["train_loss"] < 0.9 * stage0[0]["train_loss"]  # it learns
    assert all(math.isfinite(r["val_mae_mm"]) and r["val_mae_mm"] > 0 for r in stage0)  # and validates each epoch
    assert {r["stage"] for r in log} == {"0", "a", "b"}
    assert summary["val"]["mae_mm"] > 0
    model, heads = load_model(tmp_path / "m")
    assert heads is not None and model.cfg.width == 8
    # a second run resumes from the checkpoints: no stage trains again
    train(preset, tmp_path / "m", progress=False)
    log2 = (tmp_path / "m" / "train_log.jsonl").read_text().splitlines()
    assert len(log2) == len(log)


def test_misregister_shifts_within_bound_and_blurs():
    import numpy as np

    from proxytta_edge.export.train_augment import misregister

    rgb = np.zeros((40, 60, 3), np.uint8)
    rgb[:, 30:] = 255
    edges = []
    for seed in range(20):
        out = misregister(rgb, np.random.default_rng(seed), max_shift=3.0, blur_p=0.0)
        assert out.shape == rgb.shape and out.dtype == np.uint8
        edges.append(np.flatnonzero(out[20, :, 0] >= 128)[0])  # where the step crosses half height
    assert max(abs(e - 30) for e in edges) <= 3 and len(set(edges)) > 2  # shifted, by different amounts, ≤ 3 px
    sharp = np.abs(np.diff(rgb[20, :, 0].astype(int))).max()
    blurred = misregister(rgb, np.random.default_rng(0), max_shift=0.0, blur_p=1.0)
    assert np.abs(np.diff(blurred[20, :, 0].astype(int))).max() < sharp  # motion blur spreads the edge
    np.testing.assert_array_equal(misregister(rgb, np.random.default_rng(5), 3.0),
                                  misregister(rgb, np.random.default_rng(5), 3.0))  # reproducible from the seed


def test_identity_adapter_leaves_the_network_unchanged():
    """m_φ started as the identity: the network with it inserted predicts what the pretrained one did (conv and
    residual forms), so stage a begins at stage 0's accuracy."""
    import torch

    from proxytta_edge.edge_runtime.layer import init_identity
    from proxytta_edge.export.model import EdgeDC, ModelConfig

    torch.manual_seed(0)
    for kind in ("conv", "2layers"):
        net = EdgeDC(ModelConfig(width=8, adapter=kind)).eval()
        rgb, sparse = torch.rand(1, 3, 32, 48), torch.rand(1, 1, 32, 48) * (torch.rand(1, 1, 32, 48) < 0.05) * 4
        feats = net.encode(rgb, sparse)
        bypassed = net.decode(feats.image, feats)[0]
        assert not torch.allclose(net.decode(net.adapt(feats.image), feats)[0], bypassed)  # the random init differs
        init_identity(net.adapter)
        torch.testing.assert_close(net.decode(net.adapt(feats.image), feats)[0], bypassed, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="no identity form"):
        init_identity(torch.nn.Linear(2, 2))


def test_unknown_adapter_init_is_refused_before_training(tmp_path):
    with pytest.raises(KitError, match="adapter_init 'zeros' is not one of"):
        train(get_preset("tiny", adapter_init="zeros"), tmp_path / "m", progress=False)
    assert not (tmp_path / "m" / "train_log.jsonl").exists()  # nothing trained


def test_interrupted_stage_resumes_into_the_uninterrupted_run(tmp_path, monkeypatch, one_thread):
    """A run killed after stage 0's first epoch and started again ends with the weights of a run never stopped:
    the resumed epochs draw the batches the uninterrupted run drew (not the first epoch's again)."""
    import proxytta_edge.export.train as train_mod
    from safetensors.torch import load_file

    preset = get_preset("tiny")
    train(preset, tmp_path / "whole", progress=False)

    real_save = train_mod.save_state

    def save_then_die(path, tensors, meta):
        real_save(path, tensors, meta)
        if meta["stage"] == "0" and meta["epoch"] == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(train_mod, "save_state", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train(preset, tmp_path / "resumed", progress=False)
    monkeypatch.setattr(train_mod, "save_state", real_save)
    train(preset, tmp_path / "resumed", progress=False)
    whole = load_file(str(tmp_path / "whole" / "model.safetensors"))
    resumed = load_file(str(tmp_path / "resumed" / "model.safetensors"))
    assert whole.keys() == resumed.keys()
    # every stage-0 step trained BatchNorm in train mode (validation between epochs hands the mode back)
    assert int(whole["dec2.1.num_batches_tracked"]) == preset.stage0.epochs * preset.stage0.steps_per_epoch
    differ = [k for k in whole if not torch.allclose(whole[k].float(), resumed[k].float(), atol=1e-6)]
    assert not differ, differ


def test_step_random_depends_on_seed_stage_and_step_only():
    from proxytta_edge.export.train import step_random

    draw = lambda *key: step_random(*key)[0].integers(0, 1 << 30, 4).tolist()  # noqa: E731
    assert draw(0, 0, 7) == draw(0, 0, 7)
    assert len({str(draw(0, 0, 7)), str(draw(0, 0, 8)), str(draw(0, 1, 7)), str(draw(1, 0, 7))}) == 4


# Today's figures of the tiny preset (recorded with the in-memory bank before presets became config files and
# batches came from a DataLoader): stage 0 and a epoch losses, the weights after them, and stage b's heads.
TINY_REFERENCE = {
    "losses": [["0", 1, 0.5230200022459031], ["0", 2, 0.439293172955513], ["0", 3, 0.4166567325592041],
               ["a", 1, 0.47449401021003723]],
    "model_sha": "881d9dba06649fb878370918a4dda6fe5c6694975d4b62400af539ef1548a320",
    "stage_b_loss": 1.7754511535167694,
    "heads_sha": "ec6687b91217b4848fa38b28aad6154051ca36e5048d725b6ad037e85fe82afd",
}


@pytest.fixture
def one_thread():
    """The reference figures were recorded on one torch thread (reductions split over threads round otherwise)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("loader,workers", [("memory", 0), ("stream", 2)])
def test_tiny_preset_is_bit_equal_through_the_config_path(tmp_path, loader, workers, one_thread):
    """The preset file, read by the config path, trains exactly what the Python preset trained: the same epoch
    losses and the same weights, from the in-memory bank and from DataLoader workers reading the sources."""
    from proxytta_edge.export.archs import weights_sha256
    from proxytta_edge.export.train_config import RunOptions, load_config, preset_path

    preset, run = load_config(preset_path("tiny"))
    train(preset, tmp_path / "m", progress=False, run=RunOptions(loader=loader, workers=workers, device="cpu"))
    log = [json.loads(line) for line in (tmp_path / "m" / "train_log.jsonl").read_text().splitlines()]
    assert [[r["stage"], r["epoch"], r["train_loss"]] for r in log if r["stage"] != "b"] == TINY_REFERENCE["losses"]
    model, heads = load_model(tmp_path / "m")
    assert weights_sha256(model) == TINY_REFERENCE["model_sha"]
    # stage b pins the proxy heads' recipe too: a deliberate change of stage b updates these two figures
    assert [r["train_loss"] for r in log if r["stage"] == "b"] == [TINY_REFERENCE["stage_b_loss"]]
    assert weights_sha256(heads) == TINY_REFERENCE["heads_sha"]


def test_smoke_preset_first_steps_are_bit_equal_streaming(tmp_path, one_thread):
    """The smoke preset (guided EdgeDC, 240×320 with 128×160 crops, sparse-pattern and photometric augmentation,
    synthetic + 7-Scenes) streamed from its sources: its first three stage-0 losses are those of the in-memory
    bank before the change (which first loaded all 450 frames; streaming reads the 24 the steps use)."""
    from proxytta_edge.export.train import REAL_DATA, StopTraining
    from proxytta_edge.export.train_config import RunOptions

    if not REAL_DATA.is_dir():
        pytest.skip("needs the shared real-data folder (7-Scenes)")
    losses = []

    def first_steps(stage, step, loss):
        losses.append(loss)
        if len(losses) == 3:
            raise StopTraining("enough")

    with pytest.raises(StopTraining):
        train(get_preset("smoke"), tmp_path / "m", progress=False, run=RunOptions(loader="stream", device="cpu"),
              on_step=first_steps)
    assert losses == [1.1352816820144653, 0.62080317735672, 0.3820245563983917]


def test_stop_after_a_checkpoint_then_resume_gives_the_reference_weights(tmp_path, one_thread, capsys):
    """`--stop-after 0:1` ends the run after stage 0's first checkpoint (a time-limited job); the same command
    again resumes it, and the weights are the uninterrupted preset's."""
    from proxytta_edge.cli import main
    from proxytta_edge.export.archs import weights_sha256

    args = ["train", "--preset", "tiny", "--out", str(tmp_path / "m"), "--no-card", "--device", "cpu"]
    assert main(args + ["--stop-after", "0:1"]) == 0
    assert "stopped after stage 0 epoch 1" in capsys.readouterr().out
    assert not (tmp_path / "m" / "model.safetensors").exists()
    assert main(args) == 0
    assert "resuming after epoch 1" in capsys.readouterr().out
    assert weights_sha256(load_model(tmp_path / "m")[0]) == TINY_REFERENCE["model_sha"]
