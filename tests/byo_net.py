"""A network brought by a user (the worked example of docs/BRING_YOUR_OWN_NETWORK.md): a few convolutions in the
encode / adapt / decode / proxy_feature contract, trained, exported and replayed as `--arch tests.byo_net:TinyNet`."""
from __future__ import annotations

import torch
import torch.nn as nn

from proxytta_edge.edge_runtime.layer import make_adaptation_layer
from proxytta_edge.export.model import ContractNet, Encoded, ModelConfig, conv_bn, up_bn


class TinyNet(ContractNet):
    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        c = cfg.width
        self.proxy_channels = c
        self.image = nn.Sequential(conv_bn(3, 8, 2), conv_bn(8, c, 2))  # frozen image branch → 1/4
        self.depth2 = conv_bn(3, 8, 2)  # frozen sparse-depth branch at 1/2, 1/4, 1/8
        self.depth4 = conv_bn(8, c, 2)
        self.depth8 = conv_bn(c, c, 2)
        self.adapter = make_adaptation_layer(cfg.adapter, c)  # m_φ on the image feature, before fusion
        self.fuse4 = conv_bn(2 * c, c)  # everything below runs after m_φ: the decoder
        self.fuse8 = conv_bn(c, c, 2)
        self.up4 = up_bn(2 * c, c)
        self.up2 = up_bn(c, 8)
        self.up1 = nn.ConvTranspose2d(8 + 8, 8, 4, 2, 1)
        self.out = nn.Conv2d(8 + 3, 1, 3, 1, 1)

    def encode(self, rgb: torch.Tensor, sparse: torch.Tensor) -> Encoded:
        z, valid, prior = self.sparse_inputs(sparse)
        p = self.profile
        z_in = torch.cat([z / p.max_input_depth, valid, prior / p.max_depth], 1)
        d2 = self.depth2(z_in)
        d4 = self.depth4(d2)
        return Encoded(self.image(rgb), d2, d4, self.depth8(d4), z_in)

    def proxy_feature(self, a: torch.Tensor, feats: Encoded) -> torch.Tensor:
        return self._fuse(a, feats)[1]  # reads only a, d4 and d8 (the proxy-target graph gets nothing else)

    def decode(self, a: torch.Tensor, feats: Encoded) -> tuple[torch.Tensor, torch.Tensor]:
        f4, f8 = self._fuse(a, feats)
        u4 = self.up4(torch.cat([f8, feats.d8], 1))
        u2 = self.up2(u4 + f4)
        x = self.out(torch.cat([self.up1(torch.cat([u2, feats.d2], 1)), feats.z_in], 1))
        p = self.profile  # depth in the profile's range: the prior plus a bounded correction
        depth = (feats.z_in[:, 2:3] * p.max_depth + torch.tanh(x)).clamp(p.min_depth, p.max_depth)
        return depth, f8

    def _fuse(self, a: torch.Tensor, feats: Encoded) -> tuple[torch.Tensor, torch.Tensor]:
        f4 = self.fuse4(torch.cat([a, feats.d4], 1))
        return f4, self.fuse8(f4)

    def decoder_modules(self) -> list[nn.Module]:
        return [self.fuse4, self.fuse8, self.up4, self.up2, self.up1, self.out]
