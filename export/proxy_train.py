"""Stage b (docs/METHOD.md): training the proxy heads, and the figures that say whether they learned.

ℓproxy compares a null-image prediction with the real-image target q = g'(e(I, z)) (2 − 2·cos per pixel vector):
- the learned proxy p = h(g(e(I0, z))): what stage b trains;
- the trivial proxy g'(e(I0, z)): the target projector on null-image features, no predictor. Heads that did not
  learn the mapping from null-image to real-image features do no better than it.
The step itself is train.train_heads (its batches photometrically augmented where the preset asks, as in stage 0);
export/heads_retrain.py runs stage b alone on an existing model."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from .losses import loss_proxy
from .model import ContractNet, to_tensors
from .proxy import ProxyHeads


def features(model: ContractNet, rgb: torch.Tensor, sp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(e(I, z), e(I0, z)): the proxy feature with the real and with the null image, through m_φ."""
    f = model.encode(rgb, sp)
    f0 = model.encode(model.null_image(rgb), sp)
    return model.proxy_feature(model.adapt(f.image), f), model.proxy_feature(model.adapt(f0.image), f0)


@torch.no_grad()
def proxy_figures(model: ContractNet, heads: ProxyHeads, frames: list[tuple[np.ndarray, np.ndarray]],
                  image_fn: Callable[[np.ndarray], np.ndarray] | None = None) -> dict[str, float]:
    """Mean ℓproxy over `frames` ((rgb u8, sparse m) pairs) of the learned and of the trivial proxy against the
    real-image target, heads and network in eval mode (as exported). `image_fn` shifts each image first (the
    target then sees the shifted image; the null-image branches do not depend on it). `gain` = 1 − learned/trivial:
    > 0 when the heads predict the real-image target better than the trivial proxy."""
    was = {m: m.training for m in list(model.modules()) + list(heads.modules())}
    model.eval()
    heads.eval()
    learned, trivial = [], []
    try:
        for rgb, sp in frames:
            x, z = to_tensors(image_fn(rgb) if image_fn is not None else rgb, sp)
            e, e0 = features(model, x, z)
            q = heads.target(e)
            learned.append(float(loss_proxy(heads.online(e0), q)))
            trivial.append(float(loss_proxy(heads.target(e0), q)))
    finally:
        for m, mode in was.items():
            m.training = mode
    lp, tp = float(np.mean(learned)), float(np.mean(trivial))
    return {"learned": lp, "trivial": tp, "gain": 1.0 - lp / tp if tp > 0 else 0.0, "frames": len(learned)}


def bank_frames(bank: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rgb, sparse) of each frame of a train.FrameBank."""
    return list(zip(bank.rgb, bank.sparse))


@torch.no_grad()
def frame_features(model: ContractNet, frames: list[tuple[np.ndarray, np.ndarray]]
                   ) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(e, e0) pixel vectors (h·w × C) of each frame as it is, network in eval mode (validation, exact)."""
    model.eval()
    out = []
    for rgb, sp in frames:
        e, e0 = features(model, *to_tensors(rgb, sp))
        out.append((e[0].flatten(1).T.contiguous(), e0[0].flatten(1).T.contiguous()))
    return out


@torch.no_grad()
def vector_figures(heads: ProxyHeads, frames: list[tuple[torch.Tensor, torch.Tensor]],
                   bn_train: bool = False) -> dict[str, float]:
    """proxy_figures from frame_features' vectors (the same figures, without encoding again). `bn_train`: the
    heads' BatchNorm normalises with each frame's own statistics instead of the running ones (nothing is updated:
    the running statistics are restored)."""
    was = heads.training
    saved = {k: v.clone() for k, v in heads.state_dict().items()}
    heads.train(bn_train)
    learned, trivial = [], []
    for e, e0 in frames:
        q = heads.target_projector(e)
        learned.append(float(loss_proxy(heads.predictor(heads.projector(e0)), q)))
        trivial.append(float(loss_proxy(heads.target_projector(e0), q)))
    heads.load_state_dict(saved)
    heads.train(was)
    lp, tp = float(np.mean(learned)), float(np.mean(trivial))
    return {"learned": lp, "trivial": tp, "gain": 1.0 - lp / tp if tp > 0 else 0.0, "frames": len(learned)}
