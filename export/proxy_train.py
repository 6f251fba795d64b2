"""Stage b (docs/METHOD.md): training the proxy heads, and the figures that say whether they learned.

ℓproxy compares a null-image prediction with the real-image target q = g'(e(I, z)) (2 − 2·cos per pixel vector):
- the learned proxy p = h(g(e(I0, z))): what stage b trains;
- the trivial proxy g'(e(I0, z)): the target projector on null-image features, no predictor. Heads that did not
  learn the mapping from null-image to real-image features do no better than it.
Stage b augments the image photometrically (train_augment.photometric, as stage 0 with `photometric`/`augment`),
so the target sees cameras that differ in colour response and exposure, while the null-image branch cannot."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch

from .losses import loss_proxy
from .model import ContractNet, to_tensors
from .proxy import ProxyHeads
from .train_augment import photometric


@dataclass
class ByolSchedule:
    """The EMA schedule of the target projector over stage b (train.ema_base_rate / ema_rate)."""
    tau0: float
    steps: int


def features(model: ContractNet, rgb: torch.Tensor, sp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(e(I, z), e(I0, z)): the proxy feature with the real and with the null image, through m_φ."""
    f = model.encode(rgb, sp)
    f0 = model.encode(model.null_image(rgb), sp)
    return model.proxy_feature(model.adapt(f.image), f), model.proxy_feature(model.adapt(f0.image), f0)


def byol_loss(model: ContractNet, heads: ProxyHeads, bank: Any, preset: Any, step: int,
              schedule: ByolSchedule, ema_rate: Callable[[float, int, int], float],
              step_random: Callable[[int, int, int], tuple[np.random.Generator, torch.Generator]],
              sparse_aug: Any = None) -> torch.Tensor:
    """One stage-b step's loss ℓproxy(h(g(e(I0, z))), g'(e(I', z))), I' the step's photometrically augmented image
    (when the preset augments), the heads' BatchNorm in train mode (batch statistics over the pixel vectors, the
    official code's mode). `step` is Stage.run's number; the EMA follows the previous optimiser step. `bank` a
    train.FrameBank, `preset` a train.TrainPreset (this module imports nothing of train.py, which calls it)."""
    k = step - preset.seed * 1_000_003
    heads.tau = ema_rate(schedule.tau0, k, schedule.steps)
    if k > 0:
        heads.update_target()
    heads.train()
    rng, gen = step_random(preset.seed, 2, step)
    rgb, sp, _gt = bank.batch(rng, preset.batch, preset.crop, sparse_aug=sparse_aug, misalign=preset.misalign)
    if preset.augment or preset.photometric:
        rgb = photometric(rgb, gen)
    with torch.no_grad():
        e, e0 = features(model, rgb, sp)
        q = heads.target(e)
    return loss_proxy(heads.online(e0), q)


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
