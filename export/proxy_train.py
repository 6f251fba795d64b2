"""Stage b (docs/METHOD.md): training the proxy heads, and the figures that say whether they learned.

ℓproxy compares a null-image prediction with the real-image target q = g'(e(I, z)) (2 − 2·cos per pixel vector):
- the learned proxy p = h(g(e(I0, z))): what stage b trains;
- the trivial proxy g'(e(I0, z)): the target projector on null-image features, no predictor. Heads that did not
  learn the mapping from null-image to real-image features do no better than it.
Stage b augments the image photometrically (train_augment.photometric, as stage 0 with `photometric`/`augment`),
so the target sees cameras that differ in colour response and exposure, while the null-image branch cannot."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch

from .losses import loss_proxy
from .model import ContractNet, to_tensors
from .proxy import ProxyHeads
from .train_augment import photometric

if TYPE_CHECKING:
    from .train import FrameBank, TrainPreset
    from .train_augment import SparseAugment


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


def byol_loss(model: ContractNet, heads: ProxyHeads, bank: "FrameBank", preset: "TrainPreset", step: int,
              schedule: ByolSchedule, ema_rate: Callable[[float, int, int], float],
              step_random: Callable[[int, int, int], tuple[np.random.Generator, torch.Generator]],
              sparse_aug: "SparseAugment | None" = None) -> torch.Tensor:
    """One stage-b step's loss ℓproxy(h(g(e(I0, z))), g'(e(I', z))), I' the step's photometrically augmented image
    (when the preset augments), the heads' BatchNorm in train mode (batch statistics over the pixel vectors, the
    official code's mode). `step` is Stage.run's number; the EMA follows the previous optimiser step."""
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


def bank_frames(bank: "FrameBank") -> list[tuple[np.ndarray, np.ndarray]]:
    return list(zip(bank.rgb, bank.sparse))


def _cache_part(path, build: Callable[[], dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """A cached tensor file: loaded when present, else built and written atomically (a resumed run skips it)."""
    from safetensors.torch import load_file, save_file

    from proxytta_edge.adapters.atomic import atomic_path

    if path.is_file():
        return load_file(str(path))
    tensors = build()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp))
    return tensors


@torch.no_grad()
def feature_cache(model: ContractNet, bank: "FrameBank", preset: "TrainPreset", folder, samples: int,
                  pixels: int = 256, part: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """(e, e0) pixel vectors (fp16, N×C) of `samples` augmented full frames of the bank, `pixels` random positions
    each: the frame drawn with its flip, sparse dropout and colour misregistration (FrameBank.batch), the image
    photometrically augmented as in stage 0. The backbone is frozen, so stage b's cost is these encodes; the heads
    are per-pixel MLPs, so they train on the cached vectors many steps per encode. Written in parts under
    `folder` (resumable)."""
    from pathlib import Path

    from .train import step_random

    model.eval()
    es, e0s = [], []
    for j in range(0, samples, part):
        n = min(part, samples - j)

        def build() -> dict[str, torch.Tensor]:
            e_rows, e0_rows = [], []
            for k in range(0, n, 8):
                rng, gen = step_random(preset.seed, 3, j + k)
                rgb, sp, _gt = bank.batch(rng, min(8, n - k), None, misalign=preset.misalign)
                if preset.augment or preset.photometric:
                    rgb = photometric(rgb, gen)
                e, e0 = features(model, rgb, sp)
                hw = e.shape[2] * e.shape[3]
                for b in range(e.shape[0]):
                    idx = torch.as_tensor(rng.choice(hw, min(pixels, hw), replace=False))
                    e_rows.append(e[b].flatten(1).T[idx].half())
                    e0_rows.append(e0[b].flatten(1).T[idx].half())
            return {"e": torch.cat(e_rows), "e0": torch.cat(e0_rows)}

        t = _cache_part(Path(folder) / f"part{j // part:04d}-{n}x{pixels}.safetensors", build)
        es.append(t["e"])
        e0s.append(t["e0"])
    return torch.cat(es), torch.cat(e0s)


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


def train_heads_cached(model: ContractNet, preset: "TrainPreset", out, train_bank: "FrameBank",
                       val_bank: "FrameBank", hidden: int | None = None, samples: int = 2048, pixels: int = 256,
                       vectors: int = 2048, cache=None, log: Callable[[dict], None] = print
                       ) -> tuple[ProxyHeads, dict]:
    """Stage b on cached features (feature_cache): fresh heads `hidden` wide, BYOL on `vectors` random pixel
    vectors a step (BatchNorm in train mode: statistics over them), the preset's stage_b epochs/steps/lr and the
    EMA schedule of train(); resumable (the cache in parts, the heads after each epoch). Validation: the exact
    learned and trivial ℓproxy of the validation frames, and the learned one with the heads' BatchNorm in train
    mode (statistics of each frame's pixel vectors, as the official code runs the heads at test time)."""
    from pathlib import Path

    from .train import Stage, ema_base_rate, ema_rate, init_weight_left, step_random, target_movement

    torch.manual_seed(preset.seed)
    model.requires_grad_(False)
    out = Path(out)
    e_all, e0_all = feature_cache(model, train_bank, preset, cache or out / "checkpoints" / "features", samples,
                                  pixels)
    val = frame_features(model, bank_frames(val_bank))
    heads = ProxyHeads(model.proxy_channels, hidden or model.cfg.proxy_hidden, model.cfg.proxy_out, model.cfg.tau)
    steps = preset.stage_b.epochs * preset.stage_b.steps_per_epoch
    tau0 = ema_base_rate(model.cfg.tau, steps)
    target_init = [p.detach().clone() for p in heads.target_projector.parameters()]

    def step(i: int) -> torch.Tensor:
        k = i - preset.seed * 1_000_003
        heads.tau = ema_rate(tau0, k, steps)
        if k > 0:
            heads.update_target()
        heads.train()
        rng, _gen = step_random(preset.seed, 2, i)
        idx = torch.as_tensor(rng.integers(0, e_all.shape[0], vectors))
        with torch.no_grad():
            q = heads.target_projector(e_all[idx].float())
        return loss_proxy(heads.predictor(heads.projector(e0_all[idx].float())), q)

    def validate() -> dict[str, float]:
        fig = vector_figures(heads, val)
        bn = vector_figures(heads, val, bn_train=True)
        return {"proxy_loss": fig["learned"], "proxy_trivial": fig["trivial"], "proxy_gain": fig["gain"],
                "proxy_loss_bn_frame": bn["learned"], "proxy_trivial_bn_frame": bn["trivial"]}

    params = list(heads.projector.parameters()) + list(heads.predictor.parameters())
    Stage("b", out, preset.stage_b, log).run({"heads": heads}, params, step, validate, preset.seed)
    heads.eval()
    ema = {"tau0": tau0, "steps": steps, "init_weight_left": init_weight_left(tau0, steps),
           "vectors_per_step": vectors, "cached_samples": samples, "pixels_per_sample": pixels,
           **target_movement(target_init, list(heads.target_projector.parameters()))}
    return heads, ema


def train_heads(model: ContractNet, preset: "TrainPreset", out, train_bank: "FrameBank", val_bank: "FrameBank",
                hidden: int | None = None, log: Callable[[dict], None] = print) -> tuple[ProxyHeads, dict]:
    """Stage b alone on a trained network (backbone and m_φ frozen, in eval mode): fresh heads `hidden` wide
    (default: the network's config), trained with the preset's stage_b settings, resumable from
    `out`/checkpoints/b.safetensors like train()'s stage b. Returns the heads (eval mode) and the EMA figures."""
    from pathlib import Path

    from .train import Stage, ema_base_rate, ema_rate, init_weight_left, step_random, target_movement
    from .train_augment import SparseAugment

    torch.manual_seed(preset.seed)
    model.requires_grad_(False)
    model.eval()
    heads = ProxyHeads(model.proxy_channels, hidden or model.cfg.proxy_hidden, model.cfg.proxy_out, model.cfg.tau)
    steps = preset.stage_b.epochs * preset.stage_b.steps_per_epoch
    schedule = ByolSchedule(ema_base_rate(model.cfg.tau, steps), steps)
    target_init = [p.detach().clone() for p in heads.target_projector.parameters()]
    sparse_aug = SparseAugment() if preset.augment else None

    def step(i: int) -> torch.Tensor:
        return byol_loss(model, heads, train_bank, preset, i, schedule, ema_rate, step_random, sparse_aug)

    def validate() -> dict[str, float]:
        fig = proxy_figures(model, heads, bank_frames(val_bank))
        return {"proxy_loss": fig["learned"], "proxy_trivial": fig["trivial"], "proxy_gain": fig["gain"]}

    params = list(heads.projector.parameters()) + list(heads.predictor.parameters())
    Stage("b", Path(out), preset.stage_b, log).run({"heads": heads}, params, step, validate, preset.seed)
    heads.eval()
    ema = {"tau0": schedule.tau0, "steps": steps, "init_weight_left": init_weight_left(schedule.tau0, steps),
           **target_movement(target_init, list(heads.target_projector.parameters()))}
    return heads, ema
