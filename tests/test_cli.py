"""The one entry point: every subcommand is listed and has complete help; errors are one line."""
import subprocess
import sys

import pytest

from proxytta_edge.cli import COMMANDS, main

NAMES = [name for name, _, _ in COMMANDS]


def test_help_lists_every_subcommand():
    out = subprocess.run([sys.executable, "-m", "proxytta_edge.cli", "--help"], capture_output=True, text=True, check=True)
    for name in NAMES:
        assert f"    {name}" in out.stdout
    assert set(NAMES) == {"data", "train", "sensitivity", "proxy-check", "export", "verify", "info", "replay", "run", "record", "bench",
                          "sweep", "tune"}


@pytest.mark.parametrize("name", NAMES)
def test_each_subcommand_has_help(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    assert "usage: proxytta" in capsys.readouterr().out


def test_help_does_not_import_torch_or_onnx():
    code = "import sys; from proxytta_edge.cli import build_parser; build_parser(); print(sorted(m for m in ('torch', 'onnx', 'cv2', 'onnxruntime') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_missing_bundle_is_one_clear_line(tmp_path, capsys):
    assert main(["replay", "--bundle", str(tmp_path / "nope")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a bundle folder" in err[0] and "Traceback" not in err[0]


def test_the_runtime_path_imports_none_of_the_extras_it_does_not_need(tiny_bundle, tmp_path):
    """`proxytta run` on a synthetic stream with a bundle, in a fresh process: no exporter stack ([export]:
    onnx, onnxscript, onnxconverter-common, the kit's export package), no [report] matplotlib, no [sweep] ray, no
    sensor library of a sensor it does not use ([oak] depthai, [serial] pyserial), and with sparse=uniform not
    even the harris sampler's scikit-learn/scipy."""
    code = f"""
import json, sys
from proxytta_edge.cli import main
rc = main(["run", "--bundle", {str(tiny_bundle)!r}, "--source",
           "synthetic:indoor?frames=3&size=48x64&sparse=uniform:0.02", "--state", {str(tmp_path / 's.st')!r},
           "--record", {str(tmp_path / 'rec')!r}])
print(json.dumps([rc, sorted(sys.modules)]))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    rc, modules = __import__("json").loads(out.stdout.strip().splitlines()[-1])
    assert rc == 0
    top = {m.split(".")[0] for m in modules}
    kit = {m.split(".")[1] for m in modules if m.startswith("proxytta_edge.")}
    assert {"onnxruntime", "torch", "cv2", "safetensors"} <= top and "edge_runtime" in kit  # it ran the engine
    extras = {"onnx", "onnxscript", "onnxconverter_common", "matplotlib", "ray", "depthai", "serial", "sklearn",
              "scipy"}
    assert top & extras == set() and "sweeps" not in kit
    # of the kit's torch side, only the modules that declare the subcommands' flags (no model, no exporter)
    cli_modules = {"proxytta_edge.export"} | {module for _, module, _ in COMMANDS}
    assert [m for m in modules if m.startswith("proxytta_edge.export") and m not in cli_modules] == []
