"""The pretrained-weights loader against each published network's own output, and the mobilenet-dc network."""
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from proxytta_edge.adapters.errors import KitError
from proxytta_edge.export import pretrained
from proxytta_edge.export.pretrained import WEIGHTS, load_network, same_pads


def _weights(name: str):
    if not (WEIGHTS / name / "weights.safetensors").is_file():
        pytest.skip(f"pretrained weights absent: {WEIGHTS / name} (the shared weights folder)")
    return WEIGHTS / name


def _check(name: str):
    import cv2

    folder = _weights(name)
    net, quant = load_network(name)
    rgb = cv2.cvtColor(cv2.imread(str(folder / "check_input.png")), cv2.COLOR_BGR2RGB)
    with torch.no_grad():
        out = net(pretrained.image_input(rgb, quant))
    return out, json.loads((folder / "check.json").read_text())


def test_same_padding_is_tensorflows():
    assert same_pads(224, 3, 2, 1) == (0, 1)  # even size, stride 2: the extra pixel after
    assert same_pads(15, 3, 2, 1) == (1, 1)  # odd size, stride 2: symmetric
    assert same_pads(60, 3, 1, 1) == (1, 1)
    assert same_pads(33, 3, 1, 2) == (2, 2)  # dilated
    assert same_pads(8, 1, 1, 1) == (0, 0)


def test_mobilenet_v2_top5_matches_the_published_file():
    logits, ref = _check("mobilenet_v2_imagenet")
    assert logits.shape == (1, 1001)
    assert logits[0].topk(5).indices.tolist() == ref["top5_class_indices"]


def test_mobilenet_v2_softmax_scores_match_the_published_file():
    """The published file's top-5 scores, class by class: the loader's float network differs from the quantised
    original by at most 0.014 (0.120 for its 0.133); a half-pixel shift (PyTorch's symmetric padding at the
    stride-2 layers) by 0.063 (0.715 for its 0.777, 0.098 for its 0.035)."""
    logits, ref = _check("mobilenet_v2_imagenet")
    scores = torch.softmax(logits[0].double(), 0)[ref["top5_class_indices"]].numpy()
    np.testing.assert_allclose(scores, ref["top5_softmax_scores"], atol=0.025, rtol=0)


# the published DeepLab file's label map on check_input.png (LiteRT 2.3.0 on original.tflite, 513×513; its label
# histogram is check.json's exactly), as an 8-bit PNG
DEEPLAB_LABELS = Path(__file__).parent / "data" / "deeplab_check_labels.png"


def test_deeplab_label_map_matches_the_published_file_pixel_for_pixel():
    """Where each label is, not only how many: the loader's labels differ from the published map at 389 of
    263,169 pixels (0.15 %, the dequantised weights); the class logits resized without align_corners (a half-pixel
    shift of every boundary) at 2,768, which the 2 % histogram test lets through. (At 513×513 every stride-2 layer
    sees an odd size, where TensorFlow's SAME padding is symmetric: the padding itself is checked by the scores.)"""
    import cv2

    labels, _ = _check("deeplabv3_mobilenet_v2_coco_voc")
    want = cv2.imread(str(DEEPLAB_LABELS), cv2.IMREAD_UNCHANGED)
    got = labels[0].argmax(0).numpy()
    assert got.shape == want.shape == (513, 513)
    assert int((got != want).sum()) <= 0.003 * want.size


def test_deeplab_label_histogram_within_2_percent():
    labels, ref = _check("deeplabv3_mobilenet_v2_coco_voc")
    lab = labels[0].argmax(0)
    assert tuple(lab.shape) == tuple(ref["output_shape"][1:])
    n = lab.numel()
    got = {int(k): int(v) for k, v in zip(*torch.unique(lab, return_counts=True))}
    want = {int(k): v for k, v in ref["label_histogram"].items()}
    for label in set(got) | set(want):
        assert abs(got.get(label, 0) - want.get(label, 0)) <= 0.02 * n, (label, got, want)


def test_fastdepth_mean_depth_within_3_percent():
    depth, ref = _check("fastdepth_nyu")
    assert tuple(depth.shape[-2:]) == tuple(ref["output_shape"][1:3])
    assert abs(float(depth.mean()) - ref["depth_m_mean"]) <= 0.03 * ref["depth_m_mean"]
    rows = depth[0, 0, ::28].mean(1).numpy()
    np.testing.assert_allclose(rows, ref["depth_m_rows_mean_every_28"], rtol=0.03)


def test_missing_or_broken_folder_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "WEIGHTS", tmp_path)
    with pytest.raises(KitError, match="no pretrained weights"):
        load_network("mobilenet_v2_imagenet")
    with pytest.raises(KitError, match="unknown pretrained network 'resnet'"):
        load_network("resnet")
    src = _weights("mobilenet_v2_imagenet")
    dst = tmp_path / "mobilenet_v2_imagenet"
    dst.mkdir()
    shutil.copy(src / "weights.safetensors", dst)
    doc = json.loads((src / "layers.json").read_text())
    doc["layers"][3]["shape"] = [97, 16, 1, 1]  # a layer list that does not match its tensors
    (dst / "layers.json").write_text(json.dumps(doc))
    with pytest.raises(KitError, match=r"'003_conv.weight' has shape \(96, 16, 1, 1\)"):
        load_network("mobilenet_v2_imagenet")
    del doc["layers"][3]["padding"]
    (dst / "layers.json").write_text(json.dumps(doc))
    with pytest.raises(KitError, match="layers.json: not a layer list"):
        load_network("mobilenet_v2_imagenet")


# -- mobilenet-dc -----------------------------------------------------------------------------------------------
def _tiny_net(seed: int = 0, output: str = "logit"):
    from proxytta_edge.export.archs import build_network
    from proxytta_edge.export.model import ModelConfig
    from proxytta_edge.export.proxy import ProxyHeads

    torch.manual_seed(seed)
    model = build_network(ModelConfig(arch="mobilenet-dc", width=8, proxy_hidden=32, proxy_out=32,
                                      extra={"output": output}))
    assert float(model.out.weight.abs().sum()) == 0.0  # training starts from the densified prior
    torch.nn.init.normal_(model.out.weight, std=0.05)  # as trained weights: the gradient reaches m_φ
    return model.eval(), ProxyHeads(model.proxy_channels, 32, 32).eval()


def test_log_output_is_the_prior_times_exp_of_the_residual():
    model, _ = _tiny_net(output="log")
    p = model.profile
    z_in = torch.zeros(1, 3, 4, 4)
    z_in[:, 2] = 2.0 / p.max_depth  # a prior of 2 m
    residual = torch.tensor([0.0, 0.5, -0.5, 3.0]).view(1, 1, 1, 4).expand(1, 1, 4, 4)
    out = model.correct_prior(residual, z_in)[0, 0, 0]
    torch.testing.assert_close(out, torch.tensor([2.0, 2.0 * math.exp(0.5), 2.0 * math.exp(-0.5), p.max_depth]))
    with pytest.raises(KitError, match="extra.output .linear. is not one of logit, log"):
        _tiny_net(output="linear")


def test_encoder_loads_the_pretrained_body_and_its_own_learning_rate():
    from proxytta_edge.export.train import PRESETS, stage0_parameters

    _weights("mobilenet_v2_imagenet")
    model, _ = _tiny_net()
    model.load_pretrained()
    classifier, _ = load_network("mobilenet_v2_imagenet")
    x = torch.rand(1, 3, 48, 64)
    with torch.no_grad():  # the network's input scaling is the published one: the same taps
        ours = model.img.body((x - model.mean) / model.std)
        theirs = classifier.body(pretrained.image_input((x[0] * 255).permute(1, 2, 0).numpy(), (1 / 128, 128.0)))
    assert [t.shape[1] for t in ours] == [16, 24, 32, 96, 320]
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    groups = stage0_parameters(model, PRESETS["mobilenet-dc"])
    assert groups[0]["lr"] == PRESETS["mobilenet-dc"].pretrained_lr
    assert sum(p.numel() for p in groups[0]["params"]) == 1_795_936  # MobileNetV2 1.0 up to stride 32
    assert {id(p) for p in groups[1]["params"]} & {id(p) for p in model.img.body.parameters()} == set()


def test_the_image_reaches_decode_only_through_the_adaptation_layer():
    model, _ = _tiny_net()
    sparse = (torch.rand(1, 1, 48, 64) < 0.05) * 2.0
    with torch.no_grad():
        f1 = model.encode(torch.rand(1, 3, 48, 64), sparse)
        f2 = model.encode(torch.rand(1, 3, 48, 64), sparse)
    assert f1.image.shape == (1, 8, 12, 16)  # m_φ's input: width channels at 1/4
    assert not torch.equal(f1.image, f2.image)
    for a, b in zip(f1[1:], f2[1:]):
        assert torch.equal(a, b)


@pytest.mark.parametrize("output", ["logit", "log"])
def test_tiny_mobilenet_dc_exports_and_verifies(tmp_path, output):
    """The frozen encoder (depthwise convs, asymmetric pads at these odd strides) runs forward in encode only;
    the gradient graphs hold none of it; `proxytta verify`'s checks (run by the export on the written bundle):
    every graph matches torch, the gradient its finite differences."""
    import onnx

    from proxytta_edge.export.bundle_writer import export_bundle
    from tests.conftest import TINY_SIZE, TINY_STREAM

    model, heads = _tiny_net(output=output)
    out = tmp_path / "bundle"
    result = export_bundle(model, heads, *TINY_SIZE, out, variants=("fast",), parity_uri=TINY_STREAM,
                           parity_frames=1, progress=False)
    assert result.ok, [c.name for c in result.checks if not c.ok]
    assert any("finite-diff" in c.name for c in result.checks)
    assert json.loads((out / "manifest.json").read_text())["model"]["arch"] == "mobilenet-dc"

    def depthwise_3x3(name: str) -> int:
        g = onnx.load(str(out / name)).graph
        shapes = {i.name: list(i.dims) for i in g.initializer}
        return sum(1 for n in g.node if n.op_type == "Conv" and shapes.get(n.input[1], [0])[1:] == [1, 3, 3]
                   and any(a.name == "group" and a.i > 1 for a in n.attribute))
    assert depthwise_3x3("encode.onnx") == 17  # one per inverted residual block
    assert depthwise_3x3("adapt_step.onnx") == 0 and depthwise_3x3("predict.onnx") == 0
