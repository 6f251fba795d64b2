"""Bundle export with gradient graphs: verify passes, ORT gradients equal torch's reference, wrong gradients are
caught. Uses the session's tiny bundle (conftest: width 8, BN running statistics set by train-mode passes, both
variants, 48×64)."""
from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import helper, numpy_helper

from proxytta_edge.adapters import open_source
from proxytta_edge.edge_runtime.bundle import ENCODE_OUTPUTS, load_bundle, rgb_to_input, sha256_file
from proxytta_edge.edge_runtime.methods import get_method
from proxytta_edge.edge_runtime.verify import verify
from proxytta_edge.export.model import to_tensors
from proxytta_edge.export.reference import Adaptation
from proxytta_edge.cli import main
from tests.conftest import TINY_SIZE, TINY_STREAM, tiny_model

H, W = TINY_SIZE


@pytest.fixture(scope="module")
def exported(tiny_bundle: Path):
    """(bundle folder, manifest, the model and heads it was exported from)."""
    model, heads = tiny_model()
    return tiny_bundle, json.loads((tiny_bundle / "manifest.json").read_text()), model, heads


def _rehash(folder: Path, name: str) -> None:
    mpath = folder / "manifest.json"
    manifest = json.loads(mpath.read_text())
    manifest["files"][name] = sha256_file(folder / name)
    mpath.write_text(json.dumps(manifest))


def test_export_passes_verify(exported, capsys):
    path, m, model, _ = exported
    assert m["parity"]["ok"], m["parity"]["failed"]
    assert m["variants"]["fast"]["graphs"] == {"encode": "encode.onnx", "proxy_target": "proxy_target.onnx",
                                               "adapt_step": "adapt_step.onnx", "predict": "predict.onnx"}
    assert m["variants"]["full"]["graphs"]["adapt_step"] == "adapt_step_full.onnx"
    assert m["variants"]["full"]["graphs"]["encode"] == "encode_full.onnx"
    assert len(m["variants"]["full"]["bn_params"]) == 2 * len(model.decoder_batchnorms())
    assert m["parity"]["ok"] and m["parity"]["adapt_step_full.onnx"]["grad_adapted_feature cosine"] >= 0.9999
    checks = verify(path)
    assert all(c.ok for c in checks), [c.name for c in checks if not c.ok]
    names = " ".join(c.name for c in checks)
    for expected in ("onnx.checker", "grad_bn (all) cosine", "finite-diff", "loss_sm abs err", "training_mode"):
        assert expected in names
    assert main(["verify", str(path), "--directions", "3"]) == 0
    assert "all" in capsys.readouterr().out


def test_graph_io_follows_the_contract(exported):
    path, m, model, _ = exported
    g = m["graphs"]
    names = lambda f, kind: [e["name"] for e in g[f][kind]]  # noqa: E731
    for encode in ("encode.onnx", "encode_full.onnx"):  # the contract's outputs, then the hoisted tensors
        assert names(encode, "outputs")[:len(ENCODE_OUTPUTS)] == list(ENCODE_OUTPUTS)
        assert all(e["role"] == "hoisted" for e in g[encode]["outputs"][len(ENCODE_OUTPUTS):])
    step = names("adapt_step_full.onnx", "inputs")
    assert step[:14] == ["adapted_feature", "d2", "d4", "d8", "z_in", "z", "z_valid", "edge_wx", "edge_wy", "p_t",
                         "w_z", "w_sm", "w_proxy", "proxy_cutoff"]
    n_bn = len(m["variants"]["full"]["bn_params"])
    assert step[14:14 + n_bn] == m["variants"]["full"]["bn_params"]
    # then the stream BN inputs: running statistics of every decoder BN and the frame-statistics weight
    assert [e["role"] for e in g["adapt_step_full.onnx"]["inputs"][14 + n_bn:]
            if e["role"] != "hoisted"] == ["bn_statistics"] * n_bn + ["bn_alpha"]
    assert names("adapt_step_full.onnx", "outputs")[-n_bn:] == names("predict_full.onnx", "outputs")[1:]
    assert all(e["shape"] == [] for e in g["adapt_step.onnx"]["inputs"] if e["role"] == "loss_weight")
    assert names("adapt_step.onnx", "outputs") == ["loss", "loss_z", "loss_sm", "loss_proxy", "depth",
                                                   "grad_adapted_feature"]
    # the proxy path of the full variant uses only the BNs before the proxy feature (fuse4, fuse8, mix8)
    proxy_bn = [n for n in names("proxy_target_full.onnx", "inputs") if n.startswith("bn.") and n != "bn.alpha"]
    assert proxy_bn and all(n.split(".")[1] in ("fuse4", "fuse8", "mix8") for n in proxy_bn)
    props = {p.key: p.value for p in onnx.load(str(path / "adapt_step_full.onnx")).metadata_props}
    assert props["variant"] == "full" and props["graph_role"] == "adapt_step" and props["input_size"] == f"{H}x{W}"


def test_frame_invariant_work_is_done_once_per_frame_in_encode(exported):
    """No per-step graph convolves an encode output any more (the depth halves of the fusion convs, the z_in half of
    the head moved into encode); each variant's encode computes exactly the hoisted tensors its graphs read, each
    once (the fast graphs share their folded weights, so predict, proxy_target and adapt_step read the same ones)."""
    path, m, _, _ = exported
    frame = {"d2", "d4", "d8", "z_in", "z", "z_valid", "edge_wx", "edge_wy"}
    for v, spec in m["variants"].items():
        graphs = spec["graphs"]
        read = set()
        for role in ("proxy_target", "adapt_step", "predict"):
            model = onnx.load(str(path / graphs[role]))
            assert not [n.name for n in model.graph.node if n.op_type == "Conv" and n.input[0] in frame], role
            hoisted = [i.name for i in model.graph.input if i.name.startswith("hoisted.")]
            assert hoisted, role
            read |= set(hoisted)
        encode = onnx.load(str(path / graphs["encode"]))
        made = [o.name for o in encode.graph.output if o.name.startswith("hoisted.")]
        assert sorted(made) == sorted(read) and len(set(made)) == len(made)
    fast = m["variants"]["fast"]["graphs"]
    pred = {i["name"] for i in m["graphs"][fast["predict"]]["inputs"] if i["role"] == "hoisted"}
    step = {i["name"] for i in m["graphs"][fast["adapt_step"]]["inputs"] if i["role"] == "hoisted"}
    assert pred <= step  # adapt_step reads predict's tensors too (plus per-frame loss sums)


def _ort_parameter_gradients(bundle, model, variant: str, spec, frame_rgb: np.ndarray, sparse: np.ndarray):
    """The device's split: ORT encode → torch adapter → ORT proxy_target / adapt_step → a.backward(grad_a)."""
    adapter = copy.deepcopy(model.adapter).eval()
    pool = {"rgb": rgb_to_input(frame_rgb), "sparse": sparse[None, None].astype(np.float32)}
    enc = bundle.session(bundle.graph("encode", variant))
    pool.update(dict(zip([o.name for o in enc.get_outputs()], enc.run(None, pool))))
    with torch.no_grad():
        pool["adapted_null_feature"] = adapter(torch.from_numpy(bundle.null_feature)).numpy()
    a = adapter(torch.from_numpy(pool["image_feature"]))
    pool["adapted_feature"] = a.detach().numpy()
    pool.update({n: np.asarray(getattr(spec, n), np.float32) for n in ("w_z", "w_sm", "w_proxy", "proxy_cutoff")})
    pool.update({k: v for k, v in bundle.adapter_state().items() if k.startswith("bn.")})
    pool["bn.alpha"] = np.asarray(spec.bn_alpha(0), np.float32)  # the method's frame-statistics weight
    pt = bundle.session(bundle.graph("proxy_target", variant))
    pool["p_t"] = pt.run(None, {i.name: pool[i.name] for i in pt.get_inputs()})[0]
    step = bundle.session(bundle.graph("adapt_step", variant))
    out = dict(zip([o.name for o in step.get_outputs()], step.run(None, {i.name: pool[i.name] for i in step.get_inputs()})))
    a.backward(torch.from_numpy(out["grad_adapted_feature"]))
    grads = [p.grad.numpy().ravel() for p in adapter.parameters()]
    grads += [out["grad_" + n].ravel() for n in bundle.bn_params(variant)]
    return float(out["loss"]), np.concatenate(grads)


@pytest.mark.parametrize("method,variant", [("proxytta-fast", "fast"), ("proxytta", "full")])
def test_ort_gradients_equal_reference(exported, method, variant):
    path, _, model, heads = exported
    bundle = load_bundle(path)
    spec = get_method(method, model.cfg.profile)
    frame = open_source(TINY_STREAM)[3]  # not one of the two parity frames
    ref = Adaptation(model, heads, spec)
    rgb, sparse = to_tensors(frame.rgb, frame.sparse)
    total, terms, _ = ref.loss(rgb, sparse)
    ref_grads = torch.autograd.grad(total, ref.params)
    ref_flat = np.concatenate([g.numpy().ravel() for g in ref_grads])
    loss, ort_flat = _ort_parameter_gradients(bundle, model, variant, spec, frame.rgb, frame.sparse)
    assert terms["loss_proxy"] >= spec.proxy_cutoff  # the proxy term is live, so its gradient path is compared
    assert abs(loss - terms["loss"]) < 1e-4
    assert ort_flat.shape == ref_flat.shape
    cos = ort_flat @ ref_flat / (np.linalg.norm(ort_flat) * np.linalg.norm(ref_flat))
    assert cos >= 0.9999, cos


def _perturb_adapt_step(folder: Path) -> None:
    """Scale the output conv of adapt_step.onnx by 1.05 and re-hash it: a wrong graph with a consistent manifest."""
    path = folder / "adapt_step.onnx"
    m = onnx.load(str(path))
    convs = {n.input[1] for n in m.graph.node if n.op_type == "Conv"}
    # the output conv (one output channel, or its 2×2 sub-pixel phases: 4): in a random net some inner branches
    # barely reach the depth
    init = next(i for i in m.graph.initializer if i.name in convs and len(i.dims) == 4 and i.dims[0] <= 4
                and i.dims[1] > 1)
    w = numpy_helper.to_array(init)
    init.CopyFrom(numpy_helper.from_array((w * 1.05).astype(np.float32), init.name))
    onnx.save(m, str(path))
    _rehash(folder, "adapt_step.onnx")


def test_perturbed_weight_in_adapt_step_is_caught(exported, tmp_path, capsys):
    folder = tmp_path / "bad"
    shutil.copytree(exported[0], folder)
    _perturb_adapt_step(folder)
    failed = [c.name for c in verify(folder, finite_differences=False) if not c.ok]
    assert any(n.startswith("adapt_step.onnx") and "depth" in n for n in failed), failed
    assert main(["verify", str(folder), "--no-fd"]) == 1
    assert "adapt_step.onnx" in capsys.readouterr().err


def test_wrong_gradient_is_caught_by_finite_differences_alone(exported, tmp_path):
    """A gradient 10 % off (the loss untouched) fails both the parity and, without parity data, the FD check."""
    folder = tmp_path / "scaled"
    shutil.copytree(exported[0], folder)
    path = folder / "adapt_step.onnx"
    m = onnx.load(str(path))
    out = next(o for o in m.graph.output if o.name == "grad_adapted_feature")
    for node in m.graph.node:  # rename the true gradient, then output it times 1.1
        node.output[:] = ["grad_true" if o == out.name else o for o in node.output]
    m.graph.initializer.append(numpy_helper.from_array(np.asarray(1.1, np.float32), "gain"))
    m.graph.node.append(helper.make_node("Mul", ["grad_true", "gain"], [out.name]))
    onnx.save(m, str(path))
    _rehash(folder, "adapt_step.onnx")
    failed = [c.name for c in verify(folder) if not c.ok]
    assert "adapt_step.onnx grad_adapted_feature rel L2" in failed
    assert any("finite-diff" in n and n.startswith("adapt_step.onnx") for n in failed)
    # without parity data only the finite differences can see it
    manifest = json.loads((folder / "manifest.json").read_text())
    del manifest["files"]["parity.safetensors"]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    checks = verify(folder)
    failed = [c.name for c in checks if not c.ok]
    assert failed and all("finite-diff" in n and n.startswith("adapt_step.onnx ") for n in failed), failed
    fd = next(c for c in checks if c.name.startswith("adapt_step.onnx grad_adapted_feature finite-diff"))
    assert 0.05 < fd.value < 0.2


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_a_bundle_that_fails_its_checks_is_kept_beside_out_which_stays_as_it_was(exported, tmp_path, capsys):
    """The export's last step (finish_bundle: verify's checks on the staged bundle, then the move) on a staged
    bundle with a wrong adapt_step: it goes to OUT.failed and the good bundle at OUT keeps every byte; `run`
    refuses the failed one unless --allow-unverified, replay warns; --force puts it at OUT all the same."""
    from proxytta_edge.export.bundle_writer import failed_path, finish_bundle

    out, staging = tmp_path / "good", tmp_path / ".good.staging"
    shutil.copytree(exported[0], out)
    before = _tree(out)
    shutil.copytree(exported[0], staging)
    _perturb_adapt_step(staging)
    manifest = json.loads((staging / "manifest.json").read_text())
    path, checks = finish_bundle(staging, out, manifest, TINY_STREAM)
    assert path == failed_path(out) == tmp_path / "good.failed" and not staging.exists()
    assert not all(c.ok for c in checks) and _tree(out) == before
    assert json.loads((path / "manifest.json").read_text())["parity"]["ok"] is False
    run = ["run", "--bundle", str(path), "--source", TINY_STREAM, "--frames", "1", "--method", "lz"]
    assert main(run) == 1
    err = capsys.readouterr().err
    assert "failed its checks at export (adapt_step.onnx" in err and "--allow-unverified" in err
    assert main([*run, "--allow-unverified"]) == 0
    assert "warning: " in capsys.readouterr().err
    assert main(["replay", "--bundle", str(path), "--data", TINY_STREAM, "--methods", "lz", "--frames", "2",
                 "--quiet"]) == 0
    assert "warning: " in capsys.readouterr().err and "failed its checks at export" in err
    shutil.copytree(path, staging)
    forced, _ = finish_bundle(staging, out, manifest, TINY_STREAM, force=True)
    assert forced == out and json.loads((out / "manifest.json").read_text())["parity"]["ok"] is False


def _traced_and_reference_depth(model, heads, frame) -> tuple[torch.Tensor, torch.Tensor]:
    from proxytta_edge.export.bundle_writer import _Reference
    from proxytta_edge.export.onnx_export import run_spec

    ref = _Reference(model, heads, ["fast"], [frame])
    pool = ref._base_pool(frame, ref.encode)
    (pt, step, _), (pt_ref, step_ref, _) = ref.specs["fast"], ref.reference["fast"]
    traced = run_spec(step, {**pool, **run_spec(pt, pool)})["depth"]
    return traced, run_spec(step_ref, {**pool, **run_spec(pt_ref, pool)})["depth"]


def test_parity_is_checked_against_the_unfolded_model_so_a_wrong_fold_fails(monkeypatch):
    """The graphs are traced from the fast variant with its BatchNorms folded into the convs; parity's reference is
    the model as trained. The right fold agrees with it within verify's depth tolerance; a fold 1 % off in one conv
    does not (with a folded reference it would have agreed with itself)."""
    from proxytta_edge.edge_runtime.verify import DEPTH_MAX_REL, depth_max_rel
    from proxytta_edge.export import onnx_export

    model, heads = tiny_model()
    frame = open_source(TINY_STREAM)[0]
    traced, reference = _traced_and_reference_depth(model, heads, frame)
    assert depth_max_rel(traced.numpy(), reference.numpy()) <= DEPTH_MAX_REL
    right = onnx_export.fold_batchnorms

    def wrong_fold(m):
        m = right(m)
        conv = next(c for c in m.modules() if isinstance(c, torch.nn.Conv2d) and c.out_channels <= 4)
        conv.weight.mul_(1.01)
        return m

    monkeypatch.setattr(onnx_export, "fold_batchnorms", wrong_fold)
    traced, reference = _traced_and_reference_depth(model, heads, frame)
    assert depth_max_rel(traced.numpy(), reference.numpy()) > DEPTH_MAX_REL


def test_verify_runs_the_graphs_at_the_level_the_device_runs_and_at_the_graphs_own(exported):
    """The device's level ("all") and "basic": a wrong graph fails the tight tolerances at "basic", where no
    CPU-specific kernel rewrite moves the gradient; the device's rows keep their plain names."""
    from proxytta_edge.edge_runtime.verify import GRAD_REL_L2, GRAD_REL_L2_DEVICE, parity_checks

    b = load_bundle(exported[0])
    checks = parity_checks(b)
    assert {key[3] for key in b._sessions} == {"basic", "all"}  # (file, providers, threads, opt_level)
    grad = {c.metric: c.threshold for c in checks if c.metric.startswith("grad_adapted_feature rel L2")}
    assert grad == {"grad_adapted_feature rel L2 [basic]": GRAD_REL_L2, "grad_adapted_feature rel L2": GRAD_REL_L2_DEVICE}
    assert all(c.ok for c in checks), [c for c in checks if not c.ok]


# -- paths in shipped files ---------------------------------------------------------------------------------------
REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted([*REPO.glob("models/*/MODEL_CARD.md"), *REPO.glob("models/*/train_summary.json"),
                  *REPO.glob("bundles/*/manifest.json")])


def test_shipped_files_name_data_relative_to_the_checkout():
    """No model card, training summary or bundle manifest names a path of the machine that wrote it."""
    import re

    assert len(SHIPPED) >= 10
    absolute = re.compile(r"(?:^|[\s`\"':=])(/(?:work|home|root|tmp|mnt|opt|Users)/[^\s`\"']*)")
    found = {str(p.relative_to(REPO)): absolute.findall(p.read_text()) for p in SHIPPED}
    assert {k: v for k, v in found.items() if v} == {}


def test_shipped_and_exported_graphs_carry_no_build_machine_paths(exported):
    """The exporter's per-node stack traces name the exporting machine's files: neither the shipped bundles'
    graphs nor a fresh export keep them (the other node metadata, module names and scopes, stays)."""
    import re

    import onnx

    from proxytta_edge.export.bundle_writer import BUILD_TRACE_KEYS

    absolute = re.compile(r"/(?:work|home|root|tmp|mnt|opt|Users)/")
    graphs = sorted([*REPO.glob("bundles/*/*.onnx"), *Path(exported[0]).glob("*.onnx")])
    assert len(graphs) >= 12
    bad = {}
    for path in graphs:
        proto = onnx.load(str(path), load_external_data=False)
        props = [p for node in proto.graph.node for p in node.metadata_props]
        assert props, path  # metadata is kept, only the traces go
        hits = [p.key for p in props if p.key in BUILD_TRACE_KEYS or absolute.search(p.value)]
        if hits:
            bad[str(path)] = len(hits)
    assert bad == {}


def test_portable_uri_names_the_shared_folder_and_the_checkout_relatively():
    from proxytta_edge.export.shipped_paths import REPO as ROOT, SHARED, portable_uri

    assert portable_uri(f"tum:{SHARED}/data/real/tum_fr1_desk?size=240x320&frames=0:2") == \
        "tum:../shared/data/real/tum_fr1_desk?size=240x320&frames=0:2"
    assert portable_uri(f"folder:{ROOT}/recordings/a") == "folder:recordings/a"
    for kept in ("synthetic:indoor?frames=4&seed=7", "tum:../shared/data/real/x", "folder:/data/elsewhere?frames=0:2"):
        assert portable_uri(kept) == kept


def test_an_exported_manifest_names_its_parity_data_relatively(exported, tmp_path):
    """The parity frames read from ../shared by their absolute path (as the export's default finds them) are named
    `../shared/...` in the manifest the export writes."""
    from proxytta_edge.export.bundle_writer import finish_bundle
    from proxytta_edge.export.shipped_paths import SHARED

    path, m, _, _ = exported
    staging = tmp_path / "staging"
    shutil.copytree(path, staging)
    uri = f"tum:{SHARED.resolve()}/data/real/tum_fr1_desk?size=48x64&frames=0:2"
    out, _ = finish_bundle(staging, tmp_path / "bundle", copy.deepcopy(m), uri, force=True)
    assert json.loads((out / "manifest.json").read_text())["parity"]["data"] == \
        "tum:../shared/data/real/tum_fr1_desk?size=48x64&frames=0:2"


def test_the_model_card_names_data_relatively_and_the_encoder_as_derived(tmp_path):
    """The card of the shipped mobilenet-dc, rewritten from its own summary and figures with the training sources
    as the build machine named them (absolute): `../shared/...` in the card, the encoder 'derived from' the
    Apache-2.0 weights."""
    from proxytta_edge.export.card import write_card
    from proxytta_edge.export.shipped_paths import SHARED

    folder = REPO / "models" / "mobilenet-dc"
    summary = json.loads((folder / "train_summary.json").read_text())
    summary["sources_used"] = [u.replace("../shared", str(SHARED.resolve())) for u in summary["sources_used"]]
    assert any(str(SHARED.resolve()) in u for u in summary["sources_used"])
    figures = json.loads((folder / "metrics.json").read_text())
    out = tmp_path / "mobilenet-dc"
    out.mkdir()
    text = write_card(out, "proxytta train --preset mobilenet-dc", summary, figures, "MobileNet-DC")
    assert str(SHARED.resolve()) not in text and "- `7scenes:../shared/data/real/sevenscenes_redkitchen?" in text
    assert "The image encoder is derived from the pretrained MobileNetV2 1.0" in text and "(Apache-2.0)" in text
    assert "not part of it" not in text


# -- presets an export carries ------------------------------------------------------------------------------------
def test_export_carries_the_presets_of_a_preset_file_and_of_the_bundle_it_replaces(tiny_bundle, tmp_path, capsys):
    """--presets-from FILE (what `proxytta tune --presets` writes) sets the presets and their record; a re-export
    over that bundle keeps them without the flag; the export says loudly which presets no sweep chose, and `info`
    shows the same."""
    import dataclasses

    from proxytta_edge.edge_runtime.presets import presets_document

    model_dir = tiny_bundle.parent / "model"
    spec = dataclasses.replace(get_method("proxytta-fast"), lr=3e-3)
    chosen = {"proxytta-fast": {"streams": [TINY_STREAM], "metric": "mae_mm", "value": 1.5, "setting": {"lr": 3e-3},
                                "trials": 1}}
    presets = tmp_path / "presets.json"
    presets.write_text(presets_document({"proxytta-fast": spec}, chosen))
    export = ["export", "--model", str(model_dir), "--height", "48", "--width", "64", "--variant", "fast",
              "--parity", TINY_STREAM, "--quiet"]
    out = tmp_path / "b"
    assert main([*export, "--out", str(out), "--presets-from", str(presets)]) == 0
    m = load_bundle(out).manifest
    assert m["presets"]["proxytta-fast"]["lr"] == 3e-3 and m["presets_chosen"]["proxytta-fast"]["value"] == 1.5
    assert m["presets_chosen"]["proxytta-fast"]["carried_from"] == str(presets)
    err = capsys.readouterr().err
    assert "warning: presets NOT TUNED: lz, lz-lsm on" in err  # the file chose proxytta-fast only
    assert main([*export, "--out", str(out)]) == 0  # a re-export over it: its presets stay
    text = capsys.readouterr().out
    assert f"presets kept from {out}, the bundle this export replaces" in text
    again = load_bundle(out).manifest
    assert again["presets"]["proxytta-fast"] == m["presets"]["proxytta-fast"]
    assert again["presets_chosen"]["proxytta-fast"]["value"] == 1.5
    assert main(["info", str(tiny_bundle)]) == 0  # exported with the kit's built-in presets
    info = capsys.readouterr().out
    assert "presets NOT TUNED: bn-adapt-loss, lz, lz-lsm, proxytta-fast, proxytta on" in info, info[-400:]


def test_a_bundle_of_other_weights_at_out_keeps_its_presets_to_itself(tiny_bundle, tmp_path, capsys):
    from proxytta_edge.export.model import save_model

    other = tmp_path / "other-model"
    save_model(*tiny_model(seed=1), other)
    out = tmp_path / "b"
    shutil.copytree(tiny_bundle, out)
    assert main(["export", "--model", str(other), "--height", "48", "--width", "64", "--variant", "fast",
                 "--parity", TINY_STREAM, "--quiet", "--out", str(out)]) == 0
    assert f"the presets of {out} are not carried over ({out}: exported from other weights" in capsys.readouterr().out
