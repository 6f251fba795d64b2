"""BatchNorm at batch size 1 on a stream (edge_runtime/methods.py describes the schedule).

`StreamBatchNorm` normalises with μ = (1−α)·μ_run + α·μ_frame and σ² = (1−α)·σ²_run + α·σ²_frame, where α is a
buffer (`alpha`) and μ_run/σ²_run are the usual running buffers; it keeps the frame's statistics of its last call
(`last_stats`) so the caller can carry them over the stream. α = 1 is train-mode BN on one frame (TENT), α = 0 is
eval mode (source statistics). The same module runs in the reference and is traced into the full-variant graphs, so
both normalise by one definition."""
from __future__ import annotations

import torch
import torch.nn as nn


class StreamBatchNorm(nn.BatchNorm2d):
    def __init__(self, num_features: int, eps: float = 1e-5):
        super().__init__(num_features, eps=eps)
        self.register_buffer("alpha", torch.tensor(0.0))
        self.last_stats: tuple[torch.Tensor, torch.Tensor] | None = None

    @classmethod
    def like(cls, bn: nn.BatchNorm2d) -> "StreamBatchNorm":
        new = cls(bn.num_features, eps=bn.eps)
        with torch.no_grad():
            new.weight.copy_(bn.weight)
            new.bias.copy_(bn.bias)
            new.running_mean.copy_(bn.running_mean)
            new.running_var.copy_(bn.running_var)
        return new.eval()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mu_b = x.mean(dim=(0, 2, 3))
        var_b = (x - mu_b.view(1, -1, 1, 1)).pow(2).mean(dim=(0, 2, 3))  # biased, as train-mode BN normalises
        self.last_stats = (mu_b, var_b)
        a = self.alpha
        mu = (1 - a) * self.running_mean + a * mu_b
        var = (1 - a) * self.running_var + a * var_b
        scale = self.weight * torch.rsqrt(var + self.eps)
        return x * scale.view(1, -1, 1, 1) + (self.bias - mu * scale).view(1, -1, 1, 1)

    @torch.no_grad()
    def commit(self) -> None:
        """μ_run ← the mixture this frame normalised with (DUA's update with momentum α)."""
        if self.last_stats is None:
            return
        a = self.alpha
        mu_b, var_b = self.last_stats
        self.running_mean.mul_(1 - a).add_(a * mu_b.detach())
        self.running_var.mul_(1 - a).add_(a * var_b.detach())


def replace_batchnorms(model: nn.Module, paths: list[str]) -> dict[str, StreamBatchNorm]:
    """Swap the BatchNorm2d at each dotted path of `model` for a StreamBatchNorm with its weights and statistics."""
    out = {}
    for path in paths:
        parent_path, _, attr = path.rpartition(".")
        parent = model.get_submodule(parent_path) if parent_path else model
        new = StreamBatchNorm.like(getattr(parent, attr))
        setattr(parent, attr, new)
        out[path] = new
    return out


def set_alpha(bns: dict[str, StreamBatchNorm] | list[StreamBatchNorm], alpha: float) -> None:
    for bn in (bns.values() if isinstance(bns, dict) else bns):
        bn.alpha.fill_(alpha)
