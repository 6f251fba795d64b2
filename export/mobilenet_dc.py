"""MobileNet-DC: EdgeDC whose image branch is a MobileNetV2 1.0 encoder that starts from pretrained weights
(ImageNet classification by default; `cfg.extra["encoder"]` names another weights folder of the same layout,
e.g. DeepLabv3's dilated one), so that image features carry to rooms the few source scenes never showed.

The encoder's taps at strides 2, 4, 8, 16 and 32 are merged top-down into one feature at 1/4 (1×1 laterals,
nearest upsampling and sums, as a feature pyramid; the stride-2 tap through a stride-2 conv), `cfg.width`
channels: the image feature entering m_φ. So every scale of the image reaches the decoder through m_φ and
nothing bypasses it. Encoder and merge run in encode (frozen at test time, forward only); the sparse branch,
fusion, decoder with skips and the bounded correction of the densified prior are EdgeDC's. Stage 0 fine-tunes
the pretrained layers too, at their own learning rate (`pretrained_parameters`), so the shipped weights are the
kit's own; the network is built from its layout alone and the pretrained tensors are read only by
`load_pretrained`, from the weights folder, when training starts.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .model import EdgeDC, ModelConfig, conv_bn
from .pretrained import MobileNetV2Body, load_body, mobilenet_v2_layout

ENCODERS = {"mobilenet_v2_imagenet": 32, "deeplabv3_mobilenet_v2_coco_voc": 16}  # weights folder: output stride
DEFAULT_ENCODER = "mobilenet_v2_imagenet"
OUTPUTS = ("logit", "log")  # how the decoder's residual corrects the densified prior
# what a model card names as the encoder's starting point (from the folders' ATTRIBUTION.txt)
SOURCES = {
    "mobilenet_v2_imagenet": "MobileNetV2 1.0 (Sandler et al. 2018) trained on ImageNet-1k classification; "
                             "google-coral/test_data @ 104342d, mobilenet_v2_1.0_224_quant.tflite, dequantised; "
                             "Apache-2.0",
    "deeplabv3_mobilenet_v2_coco_voc": "the MobileNetV2 1.0 backbone of DeepLabv3 trained on COCO, then PASCAL VOC "
                                       "2012 segmentation; google-coral/test_data @ 104342d, "
                                       "deeplabv3_mnv2_pascal_quant.tflite, dequantised; Apache-2.0",
}
INPUT_SCALE = 128.0 / 255.0  # the published networks take (u8 - 128) / 128 = (rgb - 128/255) / (128/255)


class PyramidImageBranch(nn.Module):
    """A MobileNetV2 body and the top-down merge of its taps into one C-channel feature at 1/4."""

    def __init__(self, c: int, output_stride: int):
        super().__init__()
        self.body = MobileNetV2Body(*mobilenet_v2_layout(output_stride))
        ch = self.body.tap_channels  # 16 (1/2), 24 (1/4), 32 (1/8), 96 (1/16)[, 320 (1/32)]
        self.down2 = conv_bn(ch[0], c, 2)
        self.lateral = nn.ModuleList(nn.Conv2d(k, c, 1) for k in ch[1:])
        self.smooth = conv_bn(c, c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        taps = self.body(x)
        p = self.lateral[-1](taps[-1])
        for tap, lat in zip(reversed(taps[1:-1]), reversed(self.lateral[:-1])):
            p = F.interpolate(p, size=tap.shape[2:], mode="nearest") + lat(tap)
        return self.smooth(p + self.down2(taps[0]))


class MobileNetDC(EdgeDC):
    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        self.encoder_name = str(cfg.extra.get("encoder", DEFAULT_ENCODER))
        if self.encoder_name not in ENCODERS:
            raise ValueError(f"extra.encoder '{self.encoder_name}' is not one of {', '.join(ENCODERS)}")
        self.img = PyramidImageBranch(cfg.width, ENCODERS[self.encoder_name])
        self.mean.fill_(INPUT_SCALE)  # EdgeDC.encode normalises with these: the pretrained encoder's input
        self.std.fill_(INPUT_SCALE)
        # the residual starts at zero, so training starts from the densified prior (a random output conv starts
        # 6-7x worse than it, and the first hundreds of steps only undo that)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.output = str(cfg.extra.get("output", "logit"))
        if self.output not in OUTPUTS:
            raise ValueError(f"extra.output '{self.output}' is not one of {', '.join(OUTPUTS)}")

    def correct_prior(self, residual: torch.Tensor, z_in: torch.Tensor) -> torch.Tensor:
        """"logit": EdgeDC's bounded correction; "log": prior · exp(residual), a relative correction whose step
        means the same at 0.5 m and at 5 m, clamped to the profile's range."""
        if self.output == "logit":
            return super().correct_prior(residual, z_in)
        p = self.profile
        return (z_in[:, 2:3] * p.max_depth * torch.exp(residual)).clamp(p.min_depth, p.max_depth)

    def load_pretrained(self) -> None:
        """The encoder's weights from the pretrained weights folder (training's start; never at load time)."""
        load_body(self.img.body, self.encoder_name)

    def pretrained_source(self) -> str:
        return SOURCES[self.encoder_name]

    def pretrained_parameters(self) -> list[nn.Parameter]:
        return list(self.img.body.parameters())
