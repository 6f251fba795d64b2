"""Proxy heads (docs/METHOD.md, stage b): projector g_ψ, predictor h_ω and the EMA target projector g_ψ'.

Each is Linear → BatchNorm1d → ReLU → Linear over per-pixel vectors of the proxy feature map (B·h·w × C,
no pooling). At test time the heads are frozen and in eval mode (their BatchNorm1d uses running statistics),
so the proxy target is a fixed function of the adaptation layer's output. During stage b the target projector runs
in train mode too: its BatchNorm1d collects its own statistics (of real-image features)."""
from __future__ import annotations

import copy

import torch
import torch.nn as nn


def mlp(cin: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.BatchNorm1d(hidden), nn.ReLU(), nn.Linear(hidden, out))


def pixel_vectors(feature_map: torch.Tensor) -> torch.Tensor:
    """B×C×h×w → (B·h·w)×C."""
    return feature_map.permute(0, 2, 3, 1).reshape(-1, feature_map.shape[1])


class ProxyHeads(nn.Module):
    def __init__(self, channels: int, hidden: int = 256, out: int = 256, tau: float = 0.999):
        super().__init__()
        self.tau = tau
        self.projector = mlp(channels, hidden, out)
        self.predictor = mlp(out, hidden, out)
        self.target_projector = copy.deepcopy(self.projector)
        for p in self.target_projector.parameters():
            p.requires_grad_(False)

    def online(self, feature_map: torch.Tensor) -> torch.Tensor:
        """p = h(g(e)): the branch fed by the null image."""
        return self.predictor(self.projector(pixel_vectors(feature_map)))

    def target(self, feature_map: torch.Tensor) -> torch.Tensor:
        """q = g'(e): the branch fed by the real image."""
        return self.target_projector(pixel_vectors(feature_map))

    @torch.no_grad()
    def update_target(self) -> None:
        """EMA of the weights: ψ' ← τ·ψ' + (1 − τ)·ψ. Buffers are not copied: the target projector keeps its own
        BatchNorm running statistics, of the real-image features it sees (the online projector sees null-image
        features, whose statistics differ)."""
        for pt, p in zip(self.target_projector.parameters(), self.projector.parameters()):
            pt.mul_(self.tau).add_(p.detach(), alpha=1.0 - self.tau)
