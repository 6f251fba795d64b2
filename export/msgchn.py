"""MSG-CHN (Li, Wang, Liu, Luo: "A Multi-Scale Guided Cascade Hourglass Network for Depth Completion", WACV 2020)
in the kit's contract, written from the paper: an image hourglass gives guidance features at several scales; a
cascade of depth hourglasses runs coarse to fine (1/4, 1/2, full resolution), each fed the sparse depth of its
scale and the upsampled prediction of the previous one, its encoder guided by the image features of the matching
scales (added, as in the paper). Each stage predicts depth; the last is the output.

Placement of the adaptation layer as in the official ProxyTTA code for MSG-CHN: 32 channels at 1/4, on the image
branch. The image encoder up to 1/4 is frozen (encode); everything after m_φ (the rest of the image hourglass, the
depth cascade) is the decoder, so the guidance at every scale passes through m_φ and nothing from the image
bypasses it. The sparse pyramid (keep-nearest pooling) is computed once per frame in encode and fills the
contract's slots: d2, d4, d8 = (sparse, validity) at 1/2, 1/4, 1/8; z_in = (sparse, validity, prior) at full size.
Widths are smaller than the paper's to suit a 2-core CPU; `cfg.extra["channels"]` sets the hourglass width.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from proxytta_edge.edge_runtime.layer import make_adaptation_layer

from .model import IMAGE_MEAN, IMAGE_STD, ContractNet, Encoded, ModelConfig, conv_bn, up_bn


def keep_nearest_pool(z: torch.Tensor, k: int) -> torch.Tensor:
    """Downsample a sparse map by k, keeping the nearest measurement of each cell (never an average)."""
    inv = torch.where(z > 0, 1.0 / z.clamp_min(1e-3), torch.zeros_like(z))
    m = F.max_pool2d(inv, k, k)
    return torch.where(m > 0, 1.0 / m.clamp_min(1e-6), torch.zeros_like(m))


def upsample2(x: torch.Tensor) -> torch.Tensor:
    """Nearest ×2 upsampling of a 1-channel map as a transposed convolution with a fixed 2×2 kernel of ones: the
    gradient export handles its backward (a convolution), while upsample_nearest2d's backward has no ONNX form."""
    return F.conv_transpose2d(x, torch.ones(1, 1, 2, 2, dtype=x.dtype, device=x.device), stride=2)


class Hourglass(nn.Module):
    """One cascade unit: two stride-2 encoder levels (guidance added at each), two upsampling levels with a skip,
    a depth head. The guidance tensors must have the encoder levels' channels and sizes."""

    def __init__(self, cin: int, c: int):
        super().__init__()
        self.inp = conv_bn(cin, c)
        self.enc1 = conv_bn(c, c, 2)
        self.enc2 = conv_bn(c, 2 * c, 2)
        self.dec1 = up_bn(2 * c, c)
        self.dec0 = up_bn(c, c)
        self.head = nn.Conv2d(c, 1, 3, 1, 1)

    def forward(self, x: torch.Tensor, g1: torch.Tensor, g2: torch.Tensor,
                extra1: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        x0 = self.inp(x)
        x1 = self.enc1(x0) + g1
        if extra1 is not None:
            x1 = x1 + extra1
        x2 = self.enc2(x1) + g2
        y1 = self.dec1(x2) + x1
        y0 = self.dec0(y1) + x0
        return self.head(y0), x2


class MSGCHN(ContractNet):
    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        c = cfg.width  # the adaptation layer's channels (32 in the official placement)
        h = int(cfg.extra.get("channels", 16))  # hourglass width
        self.proxy_channels = 2 * h
        self.register_buffer("mean", torch.tensor(IMAGE_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGE_STD).view(1, 3, 1, 1), persistent=False)
        # image hourglass, encoder to 1/4 (frozen, runs in encode)
        self.img = nn.Sequential(conv_bn(3, 16), conv_bn(16, 32, 2), conv_bn(32, c, 2))
        self.adapter = make_adaptation_layer(cfg.adapter, c)
        # image hourglass after m_φ: down to 1/16 and back up to 1/2, the guidance of every scale
        self.g8 = conv_bn(c, 2 * c, 2)
        self.g16 = conv_bn(2 * c, 2 * c, 2)
        self.u8 = up_bn(2 * c, 2 * c)
        self.u4 = up_bn(2 * c, c)
        self.u2 = up_bn(c, c)
        # guidance projections onto each hourglass level's channels (1/2 … 1/16)
        self.p = nn.ModuleDict({"2": nn.Conv2d(c, h, 1), "4a": nn.Conv2d(c, h, 1), "4b": nn.Conv2d(c, 2 * h, 1),
                                "8a": nn.Conv2d(2 * c, h, 1), "8b": nn.Conv2d(2 * c, 2 * h, 1),
                                "16": nn.Conv2d(2 * c, 2 * h, 1)})
        self.d8 = nn.Conv2d(2, h, 1)  # the 1/8 sparse depth joins the first hourglass at its 1/8 level
        # the cascade: 1/4 (sparse), 1/2 (sparse + previous), full (sparse, validity, prior + previous)
        self.hg4 = Hourglass(2, h)
        self.hg2 = Hourglass(3, h)
        self.hg1 = Hourglass(4, h)

    def encode(self, rgb: torch.Tensor, sparse: torch.Tensor) -> Encoded:
        p = self.profile
        z, valid, prior = self.sparse_inputs(sparse)
        z_in = torch.cat([z / p.max_input_depth, valid, prior / p.max_depth], 1)
        pyr = []
        for k in (2, 4, 8):
            zk = keep_nearest_pool(z, k)
            pyr.append(torch.cat([zk / p.max_input_depth, (zk > 0).to(zk.dtype)], 1))
        return Encoded(self.img((rgb - self.mean) / self.std), pyr[0], pyr[1], pyr[2], z_in)

    def _guidance(self, a: torch.Tensor) -> dict[str, torch.Tensor]:
        e8 = self.g8(a)
        e16 = self.g16(e8)
        h8 = self.u8(e16) + e8
        h4 = self.u4(h8) + a
        return {"h2": self.u2(h4), "h4": h4, "h8": h8, "h16": e16}

    def _stage4(self, a: torch.Tensor, feats: Encoded, g: dict[str, torch.Tensor]):
        return self.hg4(feats.d4, self.p["8a"](g["h8"]), self.p["16"](g["h16"]), self.d8(feats.d8))

    def proxy_feature(self, a: torch.Tensor, feats: Encoded) -> torch.Tensor:
        return self._stage4(a, feats, self._guidance(a))[1]  # the first hourglass's bottleneck, 2h at 1/16

    def _depth(self, logit_residual: torch.Tensor, prior_m: torch.Tensor) -> torch.Tensor:
        p = self.profile
        prior = ((prior_m - p.min_depth) / (p.max_depth - p.min_depth)).clamp(1e-4, 1 - 1e-4)
        return p.min_depth + (p.max_depth - p.min_depth) * torch.sigmoid(torch.logit(prior) + logit_residual)

    def decode(self, a: torch.Tensor, feats: Encoded) -> tuple[torch.Tensor, torch.Tensor]:
        p = self.profile
        g = self._guidance(a)
        prior = feats.z_in[:, 2:3] * p.max_depth
        r4, bottleneck = self._stage4(a, feats, g)
        d4 = self._depth(r4, F.avg_pool2d(prior, 4))
        up4 = upsample2(d4)
        r2, _ = self.hg2(torch.cat([feats.d2, up4 / p.max_depth], 1), self.p["4a"](g["h4"]), self.p["8b"](g["h8"]))
        d2 = self._depth(r2, up4)
        up2 = upsample2(d2)
        r1, _ = self.hg1(torch.cat([feats.z_in, up2 / p.max_depth], 1), self.p["2"](g["h2"]), self.p["4b"](g["h4"]))
        return self._depth(r1, up2), bottleneck

    def decoder_modules(self) -> list[nn.Module]:
        return [self.g8, self.g16, self.u8, self.u4, self.u2, self.p, self.d8, self.hg4, self.hg2, self.hg1]
