"""From a recording to a deployed bundle: `proxytta record` writes a `folder:` recording and a ROS 2 bag,
`proxytta train --config` trains on them (streamed by DataLoader workers), and stages a + b alone on an existing
model folder (`--init`) give a model that exports and verifies."""
import json

import pytest

from proxytta_edge.cli import main

STREAM = "synthetic:indoor?frames=12&seed=3&size=48x64&sparse=uniform:0.02"
CONFIG = """
name = "from-recording"
size = [48, 64]
crop = [32, 48]
train = [{{uri = "{train}", weight = 0.7}}, {{uri = "synthetic:indoor?frames=8&seed=1&size=48x64&sparse=uniform:0.02", weight = 0.3}}]
val = ["{val}"]
batch = 4
augment = true
[stage0]
epochs = 1
steps_per_epoch = 4
[stage_a]
epochs = 1
steps_per_epoch = 2
[stage_b]
epochs = 1
steps_per_epoch = 2
[model]
width = 8
proxy_hidden = 16
proxy_out = 16
[run]
loader = "stream"
workers = 1
"""


@pytest.mark.parametrize("fmt", ["folder", "rosbag"])
def test_train_config_on_a_recording_end_to_end(tmp_path, capsys, fmt):
    rec = tmp_path / "rec"
    assert main(["record", "--source", STREAM, "--out", str(rec), "--format", fmt]) == 0
    uri = f"folder:{rec}" if fmt == "folder" else capsys.readouterr().out.split("--data ")[1].strip().strip("'")
    cfg = tmp_path / "c.toml"
    cfg.write_text(CONFIG.format(train=uri, val=uri + ("&" if "?" in uri else "?") + "frames=0:4"))
    assert main(["train", "--config", str(cfg), "--out", str(tmp_path / "m"), "--no-card", "--threads", "1"]) == 0
    summary = json.loads((tmp_path / "m" / "train_summary.json").read_text())
    assert summary["loader"] == "stream" and summary["train_frames_per_source"] == [12, 8]
    assert summary["train_weights"] == [0.7, 0.3] and summary["world_size"] == 1 and summary["device"] == "cpu"
    assert summary["val_frames"] == 4 and summary["val"]["mae_mm"] > 0
    log = [json.loads(line) for line in (tmp_path / "m" / "train_log.jsonl").read_text().splitlines()]
    assert [r["stage"] for r in log] == ["0", "a", "b"] and all(r["samples_per_s"] > 0 for r in log)


def test_stages_a_b_on_an_init_model_export_and_verify(tmp_path, capsys):
    """Someone else's backbone (here a tiny stage-0-only model) prepared for ProxyTTA: stages a and b only, the
    network from its config.json, every backbone weight kept; the model exports and verifies."""
    from safetensors.torch import load_file

    base = tmp_path / "backbone"
    assert main(["train", "--preset", "tiny", "--stages", "0", "--out", str(base), "--no-card", "--threads", "1"]) == 0
    assert not (base / "proxy_heads.safetensors").exists()  # stage b did not run: no heads
    prepared = tmp_path / "prepared"
    assert main(["train", "--preset", "tiny", "--init", str(base), "--stages", "a,b", "--out", str(prepared),
                 "--no-card", "--threads", "1"]) == 0
    log = [json.loads(line) for line in (prepared / "train_log.jsonl").read_text().splitlines()]
    assert [r["stage"] for r in log] == ["a", "b"]
    before, after = load_file(str(base / "model.safetensors")), load_file(str(prepared / "model.safetensors"))
    changed = sorted(k for k in before if not (before[k] == after[k]).all())
    assert changed and all(k.startswith("adapter.") for k in changed)  # only m_φ trained
    bundle = tmp_path / "bundle"
    assert main(["export", "--model", str(prepared), "--height", "48", "--width", "64", "--out", str(bundle),
                 "--variant", "fast", "--quiet"]) == 0
    assert main(["verify", str(bundle)]) == 0
    # a backbone whose weights do not all match the asked network is refused before any work
    capsys.readouterr()
    assert main(["train", "--preset", "tiny", "--init", str(base), "--arch", "msgchn", "--stages", "a,b",
                 "--out", str(tmp_path / "bad"), "--no-card"]) == 1
    assert "have no match there" in capsys.readouterr().err


FORK_SCRIPT = """
import sys
import cv2
import numpy as np
cv2.setNumThreads(4)
img = (np.random.rand(1200, 1600, 3) * 255).astype(np.uint8)
for _ in range(5):  # OpenCV's thread pool now exists in the trainer
    cv2.warpAffine(img, np.float32([[1, 0, 0.5], [0, 1, 0.5]]), (1600, 1200))
    cv2.GaussianBlur(img, (31, 31), 5)
from proxytta_edge.export.train import get_preset, train
from proxytta_edge.export.train_config import RunOptions
preset = get_preset("tiny", augment=True, misalign=1.0, stages=("0",))
train(preset, sys.argv[1], progress=False, run=RunOptions(loader="stream", workers=1))
print("done")
"""


def test_loader_workers_start_after_the_trainer_used_opencv_threads(tmp_path):
    """Workers are forked: a trainer that used OpenCV's thread pool (augmentation in the trainer, a probe, a test
    before) must still get batches from them, not a worker hung in its first cv2 call."""
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", FORK_SCRIPT, str(tmp_path / "m")], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0 and "done" in res.stdout, res.stderr[-2000:]
