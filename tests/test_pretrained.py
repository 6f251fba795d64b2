"""The pretrained-weights loader against each published network's own output, and the mobilenet-dc network."""
import json
import shutil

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
