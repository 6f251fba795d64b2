"""Stage b alone on a trained network (tools/retrain_heads.py): fresh proxy heads trained with train.py's stage
machinery (resumable Stage, EMA schedule, step-seeded batches), either on encoded crops every step (train_heads,
as train() runs stage b) or on cached features (train_heads_cached: the frozen encoder runs once per augmented
frame, the per-pixel heads then take many steps on its vectors)."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import torch

from .losses import loss_proxy
from .model import ContractNet
from .proxy import ProxyHeads
from .proxy_train import bank_frames, features, frame_features, vector_figures
from .train import (FrameBank, Stage, StageRun, TrainPreset, ema_base_rate, ema_rate, init_weight_left,
                    stage_recipe, step_random, target_movement)
from .train import train_heads as train_stage_b
from .train_augment import SparseAugment, photometric
from .train_data import StepBatches
from .train_dist import Place


def _cpu() -> StageRun:
    return StageRun(Place(torch.device("cpu")), progress=False)


class VectorBatches(torch.utils.data.Dataset):
    """Step i's batch for the cached path: `vectors` random rows of the cached (e, e0) pixel vectors, drawn from
    the step's own random stream (so a resumed run draws the uninterrupted run's rows)."""

    def __init__(self, e: torch.Tensor, e0: torch.Tensor, vectors: int, seed: int):
        from types import SimpleNamespace

        self.e, self.e0, self.vectors, self.seed = e, e0, vectors, seed
        self.recipe = SimpleNamespace(batch=vectors)  # Stage.run reports samples/s from it

    def __len__(self) -> int:
        return 2 ** 62

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        rng, _gen = step_random(self.seed, 2, i)
        idx = torch.as_tensor(rng.integers(0, self.e.shape[0], self.vectors))
        return self.e[idx].float(), self.e0[idx].float(), torch.zeros(0)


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
def feature_cache(model: ContractNet, bank: FrameBank, preset: TrainPreset, folder, samples: int,
                  pixels: int = 256, part: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """(e, e0) pixel vectors (fp16, N×C) of `samples` augmented full frames of the bank, `pixels` random positions
    each: the frame drawn with its flip, sparse dropout and colour misregistration (FrameBank.batch), the image
    photometrically augmented as in stage 0. The backbone is frozen, so stage b's cost is these encodes; the heads
    are per-pixel MLPs, so they train on the cached vectors many steps per encode. Written in parts under
    `folder` (resumable)."""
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


def train_heads_cached(model: ContractNet, preset: TrainPreset, out, train_bank: FrameBank,
                       val_bank: FrameBank, hidden: int | None = None, samples: int = 2048, pixels: int = 256,
                       vectors: int = 2048, cache=None, log: Callable[[dict], None] = print
                       ) -> tuple[ProxyHeads, dict]:
    """Stage b on cached features (feature_cache): fresh heads `hidden` wide, BYOL on `vectors` random pixel
    vectors a step (BatchNorm in train mode: statistics over them), the preset's stage_b epochs/steps/lr and the
    EMA schedule of train(); resumable (the cache in parts, the heads after each epoch). Validation: the exact
    learned and trivial ℓproxy of the validation frames, and the learned one with the heads' BatchNorm in train
    mode (statistics of each frame's pixel vectors, as the official code runs the heads at test time)."""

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

    def step(i: int, batch: tuple) -> torch.Tensor:
        k = i - preset.seed * 1_000_003
        heads.tau = ema_rate(tau0, k, steps)
        if k > 0:
            heads.update_target()
        heads.train()
        e, e0, _ = batch
        with torch.no_grad():
            q = heads.target_projector(e)
        return loss_proxy(heads.predictor(heads.projector(e0)), q)

    def validate() -> dict[str, float]:
        fig = vector_figures(heads, val)
        bn = vector_figures(heads, val, bn_train=True)
        return {"proxy_loss": fig["learned"], "proxy_trivial": fig["trivial"], "proxy_gain": fig["gain"],
                "proxy_loss_bn_frame": bn["learned"], "proxy_trivial_bn_frame": bn["trivial"]}

    params = list(heads.projector.parameters()) + list(heads.predictor.parameters())
    Stage("b", out, preset.stage_b, log).run({"heads": heads}, params, step, validate, preset.seed,
                                             VectorBatches(e_all, e0_all, vectors, preset.seed), _cpu())
    heads.eval()
    ema = {"tau0": tau0, "steps": steps, "init_weight_left": init_weight_left(tau0, steps),
           "vectors_per_step": vectors, "cached_samples": samples, "pixels_per_sample": pixels,
           **target_movement(target_init, list(heads.target_projector.parameters()))}
    return heads, ema


def train_heads(model: ContractNet, preset: TrainPreset, out, train_bank: FrameBank, val_bank: FrameBank,
                hidden: int | None = None, log: Callable[[dict], None] = print) -> tuple[ProxyHeads, dict]:
    """Stage b alone on a trained network (backbone and m_φ frozen, in eval mode): fresh heads `hidden` wide
    (default: the network's config), trained by train()'s own stage b on encoded crops, resumable from
    `out`/checkpoints/b.safetensors. Returns the heads (eval mode) and the EMA figures."""
    torch.manual_seed(preset.seed)
    model.requires_grad_(False)
    model.eval()
    heads = ProxyHeads(model.proxy_channels, hidden or model.cfg.proxy_hidden, model.cfg.proxy_out, model.cfg.tau)
    sparse_aug = SparseAugment() if preset.augment else None
    batches = StepBatches(train_bank, stage_recipe(preset, 2, sparse_aug, None, 1))
    ema = train_stage_b(preset, model, heads, val_bank, Path(out), log, batches, _cpu())
    heads.eval()
    return heads, ema
