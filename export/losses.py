"""ProxyTTA's losses as pure torch functions (docs/METHOD.md), shared by training, the reference and the export.

Image scale for the smoothness edge weight: RGB in [0, 1] (the official code feeds 0–255, where
exp(−|∂I|) vanishes at almost every step and the term degenerates into plain total variation; on [0, 1]
it is edge-aware as intended).
Proxy loss: 2 − 2·cos (the code's form, mean over vectors), so the paper's w_proxy values keep their scale;
it is switched off (gated to 0) once below `proxy_cutoff` (0.3 in the code)."""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F


def sparse_validity(z: torch.Tensor, kernel: int = 7, threshold_m: float = 1.5) -> torch.Tensor:
    """Valid sparse points (float mask): measured, and not more than `threshold_m` behind the nearest
    measured point in the kernel×kernel neighbourhood (the official outlier filter)."""
    measured = z > 0
    big = torch.full_like(z, 1e4)
    z_inf = torch.where(measured, z, big)
    local_min = -F.max_pool2d(-z_inf, kernel, stride=1, padding=kernel // 2)
    return (measured & (z - local_min <= threshold_m)).to(z.dtype)


def edge_weights(rgb01: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """exp(−mean_c|∂x I|), exp(−mean_c|∂y I|) with forward differences; constant per frame."""
    wx = torch.exp(-(rgb01[..., :, 1:] - rgb01[..., :, :-1]).abs().mean(1, keepdim=True))
    wy = torch.exp(-(rgb01[..., 1:, :] - rgb01[..., :-1, :]).abs().mean(1, keepdim=True))
    return wx, wy


def loss_z(depth: torch.Tensor, z: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Σ v·|d̂ − z| / Σ v."""
    return (valid * (depth - z).abs()).sum() / valid.sum().clamp_min(1.0)


def loss_smooth(depth: torch.Tensor, wx: torch.Tensor, wy: torch.Tensor) -> torch.Tensor:
    dx = (depth[..., :, 1:] - depth[..., :, :-1]).abs()
    dy = (depth[..., 1:, :] - depth[..., :-1, :]).abs()
    return (wx * dx).mean() + (wy * dy).mean()


def loss_proxy(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """2 − 2·cos(p, q), mean over vectors."""
    return (2.0 - 2.0 * F.cosine_similarity(p, q, dim=-1, eps=1e-6)).mean()


SUPERVISED_LOSSES = ("l1l2", "l1")


def supervised_loss(depth: torch.Tensor, gt: torch.Tensor, kind: str = "l1l2") -> torch.Tensor:
    """L1 + L2 on valid ground truth (the backbones' own supervised loss), or L1 alone (MAE, what is evaluated;
    L2 lets the few far, large errors dominate)."""
    v = (gt > 0).to(depth.dtype)
    n = v.sum().clamp_min(1.0)
    err = (depth - gt) * v
    l1 = err.abs().sum() / n
    return l1 if kind == "l1" else l1 + err.pow(2).sum() / n


def combine(lz: torch.Tensor, lsm: torch.Tensor, lproxy: torch.Tensor, w_z: torch.Tensor | float,
            w_sm: torch.Tensor | float, w_proxy: torch.Tensor | float,
            proxy_cutoff: torch.Tensor | float) -> torch.Tensor:
    """L = w_z·ℓz + w_sm·ℓsm + w_proxy·[ℓproxy ≥ cutoff]·ℓproxy."""
    gate = (lproxy.detach() >= proxy_cutoff).to(lproxy.dtype)
    return w_z * lz + w_sm * lsm + w_proxy * gate * lproxy


class FrameConstants(NamedTuple):
    """What the loss needs from a frame besides the prediction; constant over the inner steps (encode computes it
    once a frame on the device)."""
    z: torch.Tensor  # sparse depth clamped to the input range
    z_valid: torch.Tensor  # sparse_validity(z)
    edge_wx: torch.Tensor
    edge_wy: torch.Tensor


def frame_constants(rgb01: torch.Tensor, sparse: torch.Tensor, max_input_depth: float) -> FrameConstants:
    """The one definition of the per-frame loss constants (the reference calls it, encode.onnx traces it)."""
    z = sparse.clamp(0.0, max_input_depth)
    return FrameConstants(z, sparse_validity(z), *edge_weights(rgb01))


def objective(depth: torch.Tensor, c: FrameConstants, w_z: torch.Tensor | float, w_sm: torch.Tensor | float,
              w_proxy: torch.Tensor | float, proxy_cutoff: torch.Tensor | float, p_t: torch.Tensor | None = None,
              q: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The one definition of the test-time objective (the reference calls it, adapt_step.onnx traces it):
    (L, ℓz, ℓsm, ℓproxy); ℓproxy = 0 when no proxy target/projection is given."""
    lz = loss_z(depth, c.z, c.z_valid)
    lsm = loss_smooth(depth, c.edge_wx, c.edge_wy)
    lp = loss_proxy(p_t, q) if p_t is not None and q is not None else torch.zeros((), dtype=depth.dtype)
    return combine(lz, lsm, lp, w_z, w_sm, w_proxy, proxy_cutoff), lz, lsm, lp
