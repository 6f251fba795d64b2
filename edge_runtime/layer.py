"""The adaptation layer m_φ: the only module the device updates per frame (torch), built from the manifest."""
from __future__ import annotations

import torch
import torch.nn as nn


class ResidualAdapter(nn.Module):
    """The official "2layers" form: conv C→4C, BN, LeakyReLU 0.2, conv 4C→C, BN, plus the input."""

    def __init__(self, c: int):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(c, 4 * c, 3, 1, 1), nn.BatchNorm2d(4 * c), nn.LeakyReLU(0.2),
                                  nn.Conv2d(4 * c, c, 3, 1, 1), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


def make_adaptation_layer(kind: str, channels: int) -> nn.Module:
    """`conv`: a single 3×3 conv C→C, Kaiming init, not residual (the paper's default); `2layers`: residual."""
    if kind == "conv":
        conv = nn.Conv2d(channels, channels, 3, 1, 1)
        nn.init.kaiming_normal_(conv.weight, nonlinearity="relu")  # the official code's init
        nn.init.zeros_(conv.bias)
        return conv
    if kind == "2layers":
        return ResidualAdapter(channels)
    raise ValueError(f"unknown adaptation layer '{kind}' (conv or 2layers)")


@torch.no_grad()
def init_identity(layer: nn.Module) -> nn.Module:
    """Make m_φ the identity (a Dirac conv; a residual body whose last BatchNorm scale is zero), so that inserting it
    leaves the pretrained network's output unchanged and its supervised initialisation (stage a) starts from the
    backbone's accuracy instead of a random feature map."""
    if isinstance(layer, nn.Conv2d):
        nn.init.dirac_(layer.weight)
        if layer.bias is not None:
            nn.init.zeros_(layer.bias)
    elif isinstance(layer, ResidualAdapter):
        nn.init.zeros_(layer.body[-1].weight)
        nn.init.zeros_(layer.body[-1].bias)
    else:
        raise ValueError(f"no identity form for an adaptation layer of type {type(layer).__name__}")
    return layer
