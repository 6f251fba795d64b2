"""Pretrained networks from a weights folder (`weights.safetensors` + `layers.json`, ../shared/weights/README.md),
rebuilt in torch: MobileNetV2 (its encoder and the ImageNet classifier), DeepLabv3 on MobileNetV2, FastDepth.

The folder holds one (weight, bias) per convolution, BatchNorm folded in, in the published graph's execution
order, and per convolution its stride, dilation, groups, TensorFlow padding and fused activation; the ops between
convolutions (residual adds, pools, resizes, pads) are read from the tensor ids that wire them. TensorFlow's `SAME`
padding is done exactly: for a stride-2 layer on an even size the extra row and column go at the bottom and right
(PyTorch's symmetric `padding=k//2` would shift every feature by half a pixel).

The pretrained tensors are never part of the kit: a network built on them reads them from the folder here, and
what ships is the kit's own fine-tuned weights.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from proxytta_edge.adapters.errors import KitError

REPO = Path(__file__).resolve().parents[1]
WEIGHTS = Path(os.environ.get("PROXYTTA_WEIGHTS", REPO.parent / "shared" / "weights"))
ACTS = ("relu6", "relu", "none")


def weights_folder(name: str) -> Path:
    """`WEIGHTS/name` (PROXYTTA_WEIGHTS overrides the folder), or a clear error when it is absent."""
    path = WEIGHTS / name
    if not (path / "layers.json").is_file() or not (path / "weights.safetensors").is_file():
        raise KitError(f"{path}: no pretrained weights (layers.json and weights.safetensors; set PROXYTTA_WEIGHTS "
                       "to the folder that holds them)")
    return path


@dataclass(frozen=True)
class ConvSpec:
    """One convolution of a published graph, as layers.json lists it."""
    key: str
    cout: int
    cin: int  # per group
    k: int
    stride: int
    dilation: int
    groups: int
    padding: str  # SAME | VALID
    act: str  # relu6 | relu | none
    in_tensor: int = -1
    out_tensor: int = -1


def read_layers(folder: Path) -> tuple[list[ConvSpec], tuple[float, float]]:
    """The convolutions of layers.json and the input quantisation (scale, zero point: x = scale·(u8 − zero))."""
    path = folder / "layers.json"
    try:
        doc = json.loads(path.read_text())
        specs = []
        for i, d in enumerate(doc["layers"]):
            o, ci, kh, kw = d["shape"]
            if kh != kw or d["stride"][0] != d["stride"][1] or d["dilation"][0] != d["dilation"][1]:
                raise ValueError(f"layer {i} ({d['key']}): only square kernels, strides and dilations are handled")
            if d["padding"] not in ("SAME", "VALID") or d["act"] not in ACTS:
                raise ValueError(f"layer {i} ({d['key']}): padding {d['padding']!r} / act {d['act']!r} unknown")
            specs.append(ConvSpec(d["key"], o, ci, kh, d["stride"][0], d["dilation"][0], d["groups"], d["padding"],
                                  d["act"], d["in_tensor"], d["out_tensor"]))
        scale, zero = (float(v) for v in doc["input"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise KitError(f"{path}: not a layer list ({exc})") from None
    return specs, (scale, zero)


def same_pads(size: int, k: int, stride: int, dilation: int) -> tuple[int, int]:
    """TensorFlow SAME: output ceil(size / stride); the odd pixel of the padding goes after (bottom / right)."""
    total = max((math.ceil(size / stride) - 1) * stride + (k - 1) * dilation + 1 - size, 0)
    return total // 2, total - total // 2


class TFConv(nn.Module):
    """A convolution with its bias, TensorFlow padding and fused activation (the BatchNorm is already in it)."""

    def __init__(self, spec: ConvSpec):
        super().__init__()
        self.spec = spec
        self.conv = nn.Conv2d(spec.cin * spec.groups, spec.cout, spec.k, spec.stride, 0, spec.dilation, spec.groups)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.spec
        if s.padding == "SAME" and s.k > 1:
            top, bottom = same_pads(x.shape[-2], s.k, s.stride, s.dilation)
            left, right = same_pads(x.shape[-1], s.k, s.stride, s.dilation)
            if top == bottom and left == right:  # the convolution's own padding: no separate Pad op
                x = F.conv2d(x, self.conv.weight, self.conv.bias, s.stride, (top, left), s.dilation, s.groups)
            else:
                x = self.conv(F.pad(x, (left, right, top, bottom)))
        else:
            x = self.conv(x)
        if s.act == "relu6":
            return F.relu6(x)
        return F.relu(x) if s.act == "relu" else x


class InvertedResidual(nn.Module):
    """MobileNetV2's block: optional 1×1 expansion, 3×3 depthwise, linear 1×1 projection, the input added back
    when the shape allows (stride 1, same channels)."""

    def __init__(self, expand: ConvSpec | None, dw: ConvSpec, project: ConvSpec):
        super().__init__()
        self.expand = TFConv(expand) if expand is not None else None
        self.dw = TFConv(dw)
        self.project = TFConv(project)
        cin = expand.cin if expand is not None else dw.cout
        self.residual = dw.stride == 1 and cin == project.cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.project(self.dw(self.expand(x) if self.expand is not None else x))
        return x + y if self.residual else y


class MobileNetV2Body(nn.Module):
    """The stem and the inverted residual blocks; returns the last feature of every resolution (the taps at
    strides 2, 4, 8, 16, 32 for the classifier's layout; 2, 4, 8, 16 for a dilated one)."""

    def __init__(self, stem: ConvSpec, blocks: list[tuple[ConvSpec | None, ConvSpec, ConvSpec]]):
        super().__init__()
        self.stem = TFConv(stem)
        self.blocks = nn.ModuleList(InvertedResidual(*b) for b in blocks)
        # a tap ends every run of blocks before a stride-2 block, and the last block
        strides = [b.dw.spec.stride for b in self.blocks] + [2]
        self.taps = [i for i in range(len(self.blocks)) if strides[i + 1] == 2]
        self.tap_channels = [self.blocks[i].project.spec.cout for i in self.taps]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        taps = []
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i in self.taps:
                taps.append(x)
        return taps

    def convs(self) -> list[TFConv]:
        return [m for m in self.modules() if isinstance(m, TFConv)]


def split_mobilenet_v2(specs: list[ConvSpec], where: str) -> tuple[ConvSpec, list, list[ConvSpec]]:
    """(stem, blocks, the convolutions after the body) from a MobileNetV2 layer list; the residual adds the graph
    holds (a tensor id between a projection and the next layer) must be where the shapes put them."""
    stem, blocks, i = specs[0], [], 1
    while i < len(specs):
        if specs[i].groups > 1:
            expand, dw = None, specs[i]
            i += 1
        elif i + 1 < len(specs) and specs[i + 1].groups > 1:
            expand, dw = specs[i], specs[i + 1]
            i += 2
        else:
            break
        project = specs[i]
        i += 1
        if project.act != "none":
            raise KitError(f"{where}: layer {project.key} should be a linear projection (act none, got {project.act})")
        if i < len(specs):
            cin = expand.cin if expand is not None else dw.cout
            has_add = specs[i].in_tensor != project.out_tensor
            if has_add != (dw.stride == 1 and cin == project.cout):
                raise KitError(f"{where}: block {len(blocks)} ({project.key}): the graph's wiring "
                               f"({'an add' if has_add else 'no add'}) disagrees with its shapes")
        blocks.append((expand, dw, project))
    return stem, blocks, specs[i:]


# MobileNetV2 1.0 (Sandler et al. 2018, table 2): expansion t, channels c, repeats n, first stride s
MOBILENET_V2 = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2),
                (6, 320, 1, 1))


def mobilenet_v2_layout(output_stride: int = 32) -> tuple[ConvSpec, list]:
    """MobileNetV2 1.0's stem and blocks, built without any weights folder (a network built on it must load from
    its own safetensors alone). `output_stride` 16: the last stride-2 block runs at stride 1 and the blocks after it
    are dilated by 2 (DeepLab's layout)."""
    def conv(key: str, cout: int, cin: int, k: int = 1, stride: int = 1, dil: int = 1, groups: int = 1,
             act: str = "relu6") -> ConvSpec:
        return ConvSpec(key, cout, cin, k, stride, dil, groups, "SAME", act)

    stem, blocks, cin, stride, dil = conv("stem", 32, 3, 3, 2), [], 32, 2, 1
    for t, c, n, s in MOBILENET_V2:
        for i in range(n):
            s_i = s if i == 0 else 1
            if s_i == 2 and stride >= output_stride:
                s_i, next_dil = 1, dil * 2
            else:
                next_dil = dil
                stride *= s_i
            hidden = cin * t
            key = f"block{len(blocks)}"
            blocks.append((conv(f"{key}.expand", hidden, cin) if t != 1 else None,
                           conv(f"{key}.dw", hidden, 1, 3, s_i, dil, hidden),
                           conv(f"{key}.project", c, hidden, act="none")))
            dil = next_dil
            cin = c
    return stem, blocks


def load_body(body: "MobileNetV2Body", name: str) -> None:
    """Copy the pretrained MobileNetV2 body of the weights folder `name` into `body`; the folder's layer list
    must have the body's layout (strides, dilations, channels, padding, activations)."""
    folder = weights_folder(name)
    specs, _ = read_layers(folder)
    where = str(folder / "layers.json")
    stem, blocks, _rest = split_mobilenet_v2(specs, where)
    theirs = [stem] + [s for b in blocks for s in b if s is not None]
    ours = [c.spec for c in body.convs()]
    def layout(s: ConvSpec) -> tuple:
        return (s.cout, s.cin, s.k, s.stride, s.dilation, s.groups, s.padding, s.act)
    if [layout(s) for s in theirs] != [layout(s) for s in ours]:
        raise KitError(f"{where}: its MobileNetV2 body is not the layout the network was built with")
    load_convs(body.convs(), theirs, read_tensors(folder), str(folder / "weights.safetensors"))


def load_convs(convs: list[TFConv], specs: list[ConvSpec], tensors: dict[str, torch.Tensor], where: str) -> None:
    """Copy each spec's (weight, bias) into the matching TFConv, in order; shapes must agree."""
    if len(convs) != len(specs):
        raise KitError(f"{where}: {len(specs)} convolutions, the network has {len(convs)}")
    with torch.no_grad():
        for conv, spec in zip(convs, specs):
            for name in ("weight", "bias"):
                key = f"{spec.key}.{name}"
                if key not in tensors:
                    raise KitError(f"{where}: tensor '{key}' missing")
                dst = getattr(conv.conv, name)
                if tuple(tensors[key].shape) != tuple(dst.shape):
                    raise KitError(f"{where}: '{key}' has shape {tuple(tensors[key].shape)}, the network expects "
                                   f"{tuple(dst.shape)}")
                dst.copy_(tensors[key].float())


def read_tensors(folder: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    try:
        return load_file(str(folder / "weights.safetensors"))
    except (OSError, RuntimeError, ValueError) as exc:
        raise KitError(f"{folder / 'weights.safetensors'}: not readable as safetensors ({exc})") from None


# -- the three published networks --------------------------------------------------------------------------------
class MobileNetV2Classifier(nn.Module):
    """MobileNetV2's body, the 1×1 conv to 1280, global average pool, the logits (1001 classes, 0 = background)."""

    def __init__(self, specs: list[ConvSpec], where: str):
        super().__init__()
        stem, blocks, rest = split_mobilenet_v2(specs, where)
        if len(rest) != 2:
            raise KitError(f"{where}: expected 2 convolutions after the body (1280 features, logits), got {len(rest)}")
        self.body = MobileNetV2Body(stem, blocks)
        self.features = TFConv(rest[0])
        self.logits = TFConv(rest[1])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.features(self.body(x)[-1]).mean(dim=(2, 3), keepdim=True)
        return self.logits(f)[:, :, 0, 0]


class DeepLabV3(nn.Module):
    """DeepLabv3 on a dilated MobileNetV2 (output stride 16): image pooling and a 1×1 ASPP branch, concatenated in
    that order, projected, the class logits bilinearly resized to the input (align_corners, as the published graph)."""

    def __init__(self, specs: list[ConvSpec], where: str):
        super().__init__()
        stem, blocks, rest = split_mobilenet_v2(specs, where)
        if len(rest) != 4:
            raise KitError(f"{where}: expected 4 convolutions after the body (aspp0, image pooling, projection, "
                           f"logits), got {len(rest)}")
        self.body = MobileNetV2Body(stem, blocks)
        self.aspp0, self.pool, self.project, self.logits = (TFConv(s) for s in rest)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.body(x)[-1]
        pooled = self.pool(f.mean(dim=(2, 3), keepdim=True)).expand(-1, -1, *f.shape[2:])
        y = self.logits(self.project(torch.cat([pooled, self.aspp0(f)], 1)))
        return F.interpolate(y, size=x.shape[2:], mode="bilinear", align_corners=True)


class FastDepth(nn.Module):
    """FastDepth: a MobileNet (depthwise-separable) encoder, five NNConv decoder stages (5×5 depthwise + 1×1, then
    nearest ×2 upsampling) with additive skips from the encoder, a 1×1 head. Its VALID convolutions come after
    explicit symmetric pads in the published graph (it was converted from PyTorch); the skip adds are where the
    graph's tensor ids show an op beyond the resize and the pad."""

    def __init__(self, specs: list[ConvSpec], where: str):
        super().__init__()
        self.convs = nn.ModuleList(TFConv(s) for s in specs)
        dec = [i for i, s in enumerate(specs) if s.groups > 1 and s.k == 5]
        if not dec or any(s.padding != "VALID" for s in specs):
            raise KitError(f"{where}: not a FastDepth layer list (5×5 depthwise decoder, VALID convolutions)")
        self.n_enc = dec[0]
        # encoder features by stride: the output of the last pointwise conv at each resolution
        stride, by_stride = 1, {}
        for i in range(self.n_enc):
            stride *= specs[i].stride
            by_stride[stride] = i
        # decoder stage j = (dw, pw) at convs dec[j], dec[j]+1; its output is resized, maybe added to, padded
        self.skips: list[int | None] = []
        out_stride = stride
        for j, d in enumerate(dec):
            out_stride //= 2
            pw = specs[d + 1]
            nxt = specs[d + 2]
            ops_between = nxt.in_tensor - pw.out_tensor  # resize (+ add) (+ pad before a 5×5)
            pad = 1 if nxt.k > 1 else 0
            has_add = ops_between - 1 - pad == 1
            if has_add:
                src = by_stride.get(out_stride)
                if src is None or specs[src].cout != pw.cout:
                    raise KitError(f"{where}: decoder stage {j} adds a skip no encoder feature matches")
            self.skips.append(by_stride[out_stride] if has_add else None)
        self.dec = dec

    @staticmethod
    def _pad(x: torch.Tensor, k: int) -> torch.Tensor:
        return F.pad(x, (k // 2,) * 4) if k > 1 else x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = []
        for conv in self.convs[:self.n_enc]:
            x = conv(self._pad(x, conv.spec.k))
            feats.append(x)
        for d, skip in zip(self.dec, self.skips):
            x = self.convs[d + 1](self.convs[d](self._pad(x, 5)))
            x = F.interpolate(x, scale_factor=2.0, mode="nearest")
            if skip is not None:
                x = x + feats[skip]
        for conv in self.convs[self.dec[-1] + 2:]:
            x = conv(x)
        return x


NETWORKS = {"mobilenet_v2_imagenet": MobileNetV2Classifier, "deeplabv3_mobilenet_v2_coco_voc": DeepLabV3,
            "fastdepth_nyu": FastDepth}


def load_network(name: str) -> tuple[nn.Module, tuple[float, float]]:
    """A published network of the weights folder, rebuilt with its weights, in eval mode; and its input
    quantisation (scale, zero point)."""
    if name not in NETWORKS:
        raise KitError(f"unknown pretrained network '{name}' (known: {', '.join(NETWORKS)})")
    folder = weights_folder(name)
    specs, quant = read_layers(folder)
    net = NETWORKS[name](specs, str(folder / "layers.json"))
    convs = [m for m in net.modules() if isinstance(m, TFConv)]
    load_convs(convs, specs, read_tensors(folder), str(folder / "weights.safetensors"))
    return net.eval(), quant


def image_input(rgb_u8: np.ndarray, quant: tuple[float, float]) -> torch.Tensor:
    """H×W×3 uint8 RGB → the 1×3×H×W input the published network takes."""
    scale, zero = quant
    return (torch.as_tensor(rgb_u8).permute(2, 0, 1)[None].float() - zero) * scale
