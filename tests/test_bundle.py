"""The device-side bundle loader and `info`: hashes, schema, missing files, imports, roles, reduced precision.
One tiny random model exported once (fast variant, with fp16 and int8 predict graphs), 48×64."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest

from proxytta_edge.edge_runtime.bundle import SCHEMA, BundleError, load_bundle, sha256_file
from proxytta_edge.export.bundle_writer import export_bundle
from proxytta_edge.cli import main
from tests.conftest import tiny_model

H, W = 48, 64
DATA = f"synthetic:indoor?frames=3&seed=5&size={H}x{W}&sparse=uniform:0.02"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    model, heads = tiny_model(seed=1)
    out = tmp_path_factory.mktemp("bundle") / "tiny"
    export_bundle(model, heads, H, W, out, variants=("fast",), fp16=True, int8_calib=DATA, parity_uri=DATA,
                  parity_frames=1, progress=False)
    return out


@pytest.fixture()
def copy_of(bundle_dir: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(bundle_dir, dst)
    return dst


def test_load_bundle_reads_everything(bundle_dir: Path):
    b = load_bundle(bundle_dir)
    assert b.manifest["schema"] == SCHEMA and b.variants == ["fast"] and (b.height, b.width) == (H, W)
    assert set(b.manifest["files"]) >= {"encode.onnx", "adapt_step.onnx", "predict_fp16.onnx", "predict_int8.onnx",
                                        "adapter.safetensors", "null_feature.safetensors", "parity.safetensors"}
    for name, digest in b.manifest["files"].items():
        assert sha256_file(bundle_dir / name) == digest
    state = b.adapter_state()
    assert set(state) == {"adapter.weight", "adapter.bias"} and state["adapter.weight"].shape == (8, 8, 3, 3)
    assert b.null_feature.shape == (1, 8, H // 4, W // 4)
    sess = b.session(b.graph("predict", "fast"), threads=1)
    assert sess is b.session("predict.onnx", threads=1)  # cached
    names = [i.name for i in sess.get_inputs()]  # the contract's inputs, then what encode computes for it
    assert names[:5] == ["adapted_feature", "d2", "d4", "d8", "z_in"]
    assert names[5:] and all(n.startswith("hoisted.") for n in names[5:])
    props = {p.key: p.value for p in onnx.load(str(bundle_dir / "predict_int8.onnx")).metadata_props}
    assert props["schema"] == SCHEMA and props["graph_role"] == "predict_int8" and props["profile"] == "indoor"
    with pytest.raises(BundleError, match="variant 'full' not exported"):
        b.graph("adapt_step", "full")


def test_reduced_precision_figures(bundle_dir: Path):
    rp = load_bundle(bundle_dir).manifest["reduced_precision"]
    for kind in ("fp16", "int8"):
        f = rp[kind]
        assert f["mae_mm_fp32"] > 0 and np.isfinite(f["mae_mm"])
        assert abs(f["rel_change"]) < 0.05, f  # fp16 ~1e-4, int8 ~1e-3 on this model
    assert rp["int8"]["calib_frames"] == 3


def _one_line_error(path: Path, needle: str) -> str:
    with pytest.raises(BundleError) as info:
        load_bundle(path)
    msg = str(info.value)
    assert "\n" not in msg and needle in msg, msg
    return msg


def test_tampered_file_is_refused(copy_of: Path):
    f = copy_of / "adapt_step.onnx"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))
    assert "sha256" in _one_line_error(copy_of, "adapt_step.onnx")


def test_missing_file_is_refused(copy_of: Path):
    (copy_of / "null_feature.safetensors").unlink()
    assert "missing" in _one_line_error(copy_of, "null_feature.safetensors")


def test_wrong_schema_is_refused(copy_of: Path):
    mpath = copy_of / "manifest.json"
    m = json.loads(mpath.read_text())
    m["schema"] = "proxytta-bundle/0"
    mpath.write_text(json.dumps(m))
    msg = _one_line_error(copy_of, "manifest.json")
    assert "proxytta-bundle/0" in msg and SCHEMA in msg
    (copy_of / "manifest.json").unlink()
    _one_line_error(copy_of, "manifest.json")


def test_cli_refuses_a_damaged_bundle_in_one_line(copy_of: Path, capsys):
    (copy_of / "predict.onnx").write_bytes(b"not onnx")
    assert main(["verify", str(copy_of)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "predict.onnx" in err and "Traceback" not in err


def test_device_side_imports_no_exporter():
    code = ("import proxytta_edge.edge_runtime.bundle, proxytta_edge.edge_runtime.verify, proxytta_edge.edge_runtime.cmd_verify, proxytta_edge.edge_runtime.cmd_info, sys; "
            "bad = [m for m in sys.modules if m == 'proxytta_edge.export' or m.startswith(('proxytta_edge.export.', 'onnxscript', 'torch.onnx'))]; "
            "print(','.join(bad) or 'clean')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert out.stdout.strip() == "clean"


def test_verify_without_torch_imports(bundle_dir: Path):
    """verify on a bundle runs without importing torch at all (a device may lack it)."""
    code = (f"from proxytta_edge.edge_runtime.verify import verify; import sys; c = verify({str(bundle_dir)!r}, directions=2); "
            "assert all(x.ok for x in c), [x.name for x in c if not x.ok]; print('torch' in sys.modules, len(c))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr[-2000:]
    loaded, n = out.stdout.split()
    assert loaded == "False" and int(n) > 20


def test_info_prints_graphs_roles_presets_and_figures(bundle_dir: Path, capsys):
    assert main(["info", str(bundle_dir)]) == 0
    text = capsys.readouterr().out
    for needle in ("adapt_step.onnx", "predict_int8.onnx", "frame_rgb", "loss_weight", "loss_constant",
                   "adapted_feature", "grad_adapted_feature", "proxy_target", "proxytta-fast", "lz-lsm",
                   "reduced precision", "int8:", "all checks passed"):
        assert needle in text, needle
    assert main(["info", str(bundle_dir), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["schema"] == SCHEMA


_POOLED = """
import json, sys
import numpy as np
from proxytta_edge.edge_runtime.bench.worker import random_frame
from proxytta_edge.edge_runtime.bundle import load_bundle, ort_session, shared_thread_pool, use_shared_thread_pool
from proxytta_edge.edge_runtime.engine import Engine
from proxytta_edge.edge_runtime.methods import get_method, methods_from_manifest
bundle_dir, out = sys.argv[1], sys.argv[2]
on = use_shared_thread_pool(2)
b = load_bundle(bundle_dir)
engine = Engine(b, get_method("proxytta-fast", table=methods_from_manifest(b.presets)), threads=2)
depths = [engine.process(*random_frame(b.height, b.width)).depth for _ in range(2)]
np.save(out, np.stack(depths))
import onnxruntime as ort
try:
    ort.InferenceSession(str(b.path / "encode.onnx"), providers=["CPUExecutionProvider"])
    plain = "accepted"
except Exception:
    plain = "refused"
ort_session(str(b.path / "encode.onnx"))  # the kit's own sessions join the pool
print(json.dumps({"on": on, "shared": shared_thread_pool(), "plain_session": plain}))
"""


def test_the_shared_thread_pool_gives_the_same_adaptation_and_the_kit_sessions_join_it(bundle_dir, tmp_path):
    """use_shared_thread_pool (what the device-side console commands turn on) runs the engine's sessions on one
    process-wide onnxruntime pool: the same depths after adapting on two frames as with a pool per session; once on,
    onnxruntime refuses a session with a pool of its own, and ort_session (the kit's) joins instead. In a
    subprocess, because the pool is the process's for good. PROXYTTA_ORT_POOL=own keeps a pool per session."""
    import os

    from proxytta_edge.edge_runtime.bench.worker import random_frame
    from proxytta_edge.edge_runtime.engine import Engine
    from proxytta_edge.edge_runtime.methods import get_method, methods_from_manifest

    b = load_bundle(bundle_dir)
    engine = Engine(b, get_method("proxytta-fast", table=methods_from_manifest(b.presets)), threads=2)
    want = np.stack([engine.process(*random_frame(H, W)).depth for _ in range(2)])
    for pool, expect in (("shared", True), ("own", False)):
        out = tmp_path / f"{pool}.npy"
        res = subprocess.run([sys.executable, "-c", _POOLED, str(bundle_dir), str(out)], capture_output=True,
                             text=True, env={**os.environ, "PROXYTTA_ORT_POOL": pool}, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        report = json.loads(res.stdout.strip().splitlines()[-1])
        assert report["on"] is expect and report["shared"] is expect
        assert report["plain_session"] == ("refused" if expect else "accepted")
        np.testing.assert_allclose(np.load(out), want, rtol=1e-5, atol=1e-6)


_BROKEN_POOL = """
import json, sys
from onnxruntime.capi import _pybind_state
import numpy as np
from proxytta_edge.edge_runtime.bundle import load_bundle, shared_pool_note, shared_thread_pool, use_shared_thread_pool
if sys.argv[2] == "signature":  # a later onnxruntime that takes other arguments
    _pybind_state.set_global_thread_pool_sizes = lambda intra: None
elif sys.argv[2] == "no-op":  # one that accepts the call and builds no pool
    _pybind_state.set_global_thread_pool_sizes = lambda *a: None
else:  # one without it
    del _pybind_state.set_global_thread_pool_sizes
notes = []
on = use_shared_thread_pool(1, report=notes.append)
b = load_bundle(sys.argv[1])
sess = b.session(b.graph("predict"))
feeds = {i.name: np.zeros([d if isinstance(d, int) else 1 for d in i.shape], np.float32) for i in sess.get_inputs()}
sess.run(None, feeds)
print(json.dumps({"on": on, "shared": shared_thread_pool(), "note": shared_pool_note(), "reported": notes}))
"""


@pytest.mark.parametrize("change", ["signature", "no-op", "gone"])
def test_a_changed_private_pool_api_falls_back_to_a_pool_per_session(bundle_dir, change):
    """The process-wide pool rests on onnxruntime's private set_global_thread_pool_sizes: whatever becomes of it (a
    changed signature, a call that builds nothing, no such function), the self-test at start-up turns the shared pool
    off, says why once, and the bundle's sessions run on pools of their own."""
    res = subprocess.run([sys.executable, "-c", _BROKEN_POOL, str(bundle_dir), change], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["on"] is False and report["shared"] is False
    assert report["note"] and report["reported"] == [f"onnxruntime: no shared thread pool ({report['note']}); "
                                                     "each session keeps its own"]
    assert {"signature": "TypeError", "no-op": "Error", "gone": "AttributeError"}[change] in report["note"]


def test_onnxruntime_error_types_survive_a_changed_private_module(monkeypatch, bundle_dir):
    """The frame loop catches onnxruntime's own exception classes (they derive from Exception alone). They come from
    a private module; with that module emptied, the class a real failing run raises is still among them, found by
    the public self-test."""
    import types

    import onnxruntime.capi

    from proxytta_edge.edge_runtime import bundle as bundle_mod
    from proxytta_edge.edge_runtime.service import frame_errors

    b = load_bundle(bundle_dir)
    sess = b.session(b.graph("predict"))
    with pytest.raises(Exception) as real:
        sess.run(None, {i.name: np.zeros(3, np.float64) for i in sess.get_inputs()})
    assert type(real.value) in frame_errors()
    monkeypatch.setattr(onnxruntime.capi, "onnxruntime_pybind11_state", types.ModuleType("reshaped"))
    bundle_mod.ort_error_types.cache_clear()
    try:
        assert type(real.value) in bundle_mod.ort_error_types()
        assert Exception not in frame_errors()
    finally:
        monkeypatch.undo()
        bundle_mod.ort_error_types.cache_clear()
