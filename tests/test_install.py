"""A non-editable install finds the shipped default bundle and model: the wheel `pip wheel` builds from this
checkout, installed into a fresh venv, runs `proxytta replay` and `proxytta bench --frames 2` from another folder
without --bundle or --model. The venv reuses this environment's third-party packages through a .pth file (no
torch download), so the only proxytta_edge it can import is the wheel's. About a minute on 2 busy cores (the
wheel holds the 25 MB of the default bundle and model)."""
from __future__ import annotations

import json
import os
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MAX_PACKAGE_DATA_MB = 30  # the one default bundle (21 MB) and its model (3.4 MB)


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("install")
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp / "wheel"),
                          str(REPO)], capture_output=True, text=True, timeout=600)
    if res.returncode != 0 and "No matching distribution found for setuptools" in res.stderr:
        pytest.skip("building a wheel needs setuptools>=77 from a package index, which this machine cannot reach")
    assert res.returncode == 0, res.stderr[-3000:]
    (wheel,) = (tmp / "wheel").glob("proxytta_edge-*.whl")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    purelib = Path(subprocess.run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig."
                                   "get_paths()['purelib'])"], capture_output=True, text=True, check=True).stdout.strip())
    # this environment's third-party packages (torch, onnxruntime, ...) as plain path entries: a path listed in a
    # .pth file is not a site directory, so the editable install of this checkout that lives there stays inactive
    ours = [p for p in [*site.getsitepackages(), sysconfig.get_paths()["purelib"], *sys.path]
            if p.endswith("site-packages")]
    (purelib / "third_party.pth").write_text("\n".join(dict.fromkeys(ours)) + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "-q",
                    "--no-deps", "--no-index", str(wheel)], check=True, timeout=300, capture_output=True)
    return venv


pytestmark = pytest.mark.install


def test_the_wheel_ships_one_default_bundle_and_its_model(installed):
    (wheel,) = installed.parent.glob("wheel/proxytta_edge-*.whl")
    data = [i for i in zipfile.ZipFile(wheel).infolist() if "/bundles/" in i.filename or "/models/" in i.filename]
    assert {Path(i.filename).parts[1:3] for i in data} == {("bundles", "default"), ("models", "default")}
    assert sum(i.file_size for i in data) / 1e6 < MAX_PACKAGE_DATA_MB


def test_replay_and_bench_without_bundle_run_from_another_folder(installed, tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PROXYTTA_HOME")}
    py = installed / "bin" / "python"
    where = subprocess.run([str(py), "-c", "import json, proxytta_edge.defaults as d; print(json.dumps("
                            "[d.__file__, str(d.DEFAULT_BUNDLE), str(d.DEFAULT_MODEL)]))"], capture_output=True,
                           text=True, check=True, cwd=tmp_path, env=env)
    module, bundle, model = json.loads(where.stdout)
    assert module.startswith(str(installed)) and bundle.startswith(str(installed)) and model.startswith(str(installed))
    proxytta = str(installed / "bin" / "proxytta")
    replay = subprocess.run([proxytta, "replay", "--data", "synthetic:indoor?frames=2&seed=3", "--methods", "lz",
                             "--trials", "1", "--threads", "1", "--quiet"], capture_output=True, text=True,
                            cwd=tmp_path, env=env, timeout=300)
    assert replay.returncode == 0, replay.stderr[-2000:]
    assert "lz" in replay.stdout
    # one method, one mode, no torch.compile'd reference: what is under test is that the defaults are found
    bench = subprocess.run([proxytta, "bench", "--frames", "2", "--warmup", "0", "--methods", "lz", "--modes",
                            "adapt-then-predict", "--no-compiled", "--worker-frames", "2", "--threads", "1", "--json"],
                           capture_output=True, text=True, cwd=tmp_path, env=env, timeout=400)
    assert bench.returncode == 0, bench.stderr[-2000:]
    assert json.loads(bench.stdout[bench.stdout.index("{"):])["frames"] == 2
