"""Source-domain stages: a short run lowers the loss, writes safetensors + JSON, and resumes."""
import json

from proxytta_edge.export.model import load_model
from proxytta_edge.export.train import get_preset, train


def test_tiny_training_run_lowers_loss_and_resumes(tmp_path):
    preset = get_preset("tiny")
    summary = train(preset, tmp_path / "m", progress=False)
    log = [json.loads(line) for line in (tmp_path / "m" / "train_log.jsonl").read_text().splitlines()]
    stage0 = [r for r in log if r["stage"] == "0"]
    assert len(stage0) == preset.stage0.epochs
    assert stage0[-1]["val_mae_mm"] < stage0[0]["val_mae_mm"]  # the validation error falls
    assert {r["stage"] for r in log} == {"0", "a", "b"}
    assert summary["val"]["mae_mm"] > 0
    model, heads = load_model(tmp_path / "m")
    assert heads is not None and model.cfg.width == 8
    # a second run resumes from the checkpoints: no stage trains again
    train(preset, tmp_path / "m", progress=False)
    log2 = (tmp_path / "m" / "train_log.jsonl").read_text().splitlines()
    assert len(log2) == len(log)
