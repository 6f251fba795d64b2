"""Bring your own network, end to end through the CLI (docs/BRING_YOUR_OWN_NETWORK.md's worked example):
`--arch tests.byo_net:TinyNet` trained a few steps, exported with gradient graphs, verified, replayed on both
backends; the manifest names the arch and the weights' hash, and the torch side refuses other weights."""
import json

import torch

from proxytta_edge.export.model import load_model, save_model
from proxytta_edge.cli import main
from tests.conftest import TINY_STREAM

ARCH = "tests.byo_net:TinyNet"


def test_own_network_trains_exports_verifies_and_replays(tmp_path, capsys):
    model_dir, bundle = tmp_path / "m", tmp_path / "b"
    assert main(["train", "--preset", "tiny", "--arch", ARCH, "--out", str(model_dir), "--no-card"]) == 0
    assert json.loads((model_dir / "config.json").read_text())["arch"] == ARCH
    model, heads = load_model(model_dir)
    assert type(model).__name__ == "TinyNet" and heads is not None

    assert main(["export", "--model", str(model_dir), "--arch", ARCH, "--height", "48", "--width", "64",
                 "--out", str(bundle), "--variant", "fast", "--parity", TINY_STREAM, "--parity-frames", "1",
                 "--quiet"]) == 0
    manifest = json.loads((bundle / "manifest.json").read_text())
    assert manifest["model"]["arch"] == ARCH and len(manifest["model"]["weights_sha256"]) == 64
    assert main(["verify", str(bundle)]) == 0  # parity and finite differences of the gradient graph

    capsys.readouterr()
    results = {}
    for backend in ("onnx", "torch"):
        assert main(["replay", "--bundle", str(bundle), "--data", TINY_STREAM, "--methods", "none,proxytta-fast",
                     "--trials", "1", "--backend", backend, "--model", str(model_dir), "--quiet", "--json"]) == 0
        results[backend] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["methods"]
    for name in ("none", "proxytta-fast"):  # the edge engine and the torch reference agree on the own network
        onnx, ref = results["onnx"][name]["mae_mm"]["mean"], results["torch"][name]["mae_mm"]["mean"]
        assert abs(onnx - ref) <= 0.01 * ref

    # other weights than the bundle's: the torch side refuses them, naming the hash
    with torch.no_grad():
        model.out.bias.add_(0.01)
    save_model(model, heads, tmp_path / "other")
    assert main(["replay", "--bundle", str(bundle), "--data", TINY_STREAM, "--methods", "none", "--trials", "1",
                 "--backend", "torch", "--model", str(tmp_path / "other"), "--quiet"]) == 1
    assert "weights sha256" in capsys.readouterr().err
    # and a model folder of another arch than --arch asks for
    assert main(["sensitivity", "--model", str(model_dir), "--arch", "edgedc", "--data", TINY_STREAM]) == 1
    assert "not --arch edgedc" in capsys.readouterr().err


def test_unknown_or_incomplete_arch_is_one_clear_line(tmp_path, capsys):
    assert main(["train", "--preset", "tiny", "--arch", "nosuch", "--out", str(tmp_path / "m")]) == 1
    assert "unknown arch 'nosuch'" in capsys.readouterr().err
    assert main(["train", "--preset", "tiny", "--arch", "tests.byo_net:ModelConfig", "--out", str(tmp_path / "m")]) == 1
    assert "is not a torch.nn.Module class" in capsys.readouterr().err
