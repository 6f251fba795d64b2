"""Source-domain stages (docs/METHOD.md): stage 0 supervised pretraining of the backbone (m_φ bypassed),
stage a the adaptation layer alone, stage b the proxy heads (BYOL). Each stage is resumable from its
checkpoint, validates after every epoch, and appends to a JSON-lines log. Batches come from DataLoader workers
(train_data), on the CPU or a GPU, in one process or several under torchrun (train_dist); docs/TRAINING.md."""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from proxytta_edge.adapters.errors import KitError
from proxytta_edge.edge_runtime.metrics import depth_metrics, mean_metrics
from proxytta_edge.edge_runtime.layer import init_identity
from proxytta_edge.edge_runtime.statefile import load_optimizer_tensors, load_state, optimizer_tensors, save_state

from .archs import build_network
from .losses import loss_proxy, supervised_loss
from .model import ContractNet, ModelConfig, save_model, to_tensors
from .proxy import ProxyHeads
from .proxy_train import bank_frames, proxy_figures
from .proxy_train import features as proxy_features
from .shipped_paths import portable_uri
from .train_augment import SparseAugment
from .train_data import (MEMORY_FRAMES_MAX, BatchRecipe, LazyFrames, StepBatches, draw_batch, source_length,
                         step_loader, step_random)
from .train_dist import Place, autocast, average_gradients, barrier, grad_scaler, mean_over_ranks, on_cpu, wrap
from .train_recipe import ADAPTER_INITS, REAL_DATA, REPO, StageConfig, TrainPreset, resolve_path, resolve_uri

__all__ = ["ADAPTER_INITS", "REAL_DATA", "REPO", "StageConfig", "TrainPreset", "resolve_path", "resolve_uri"]

def _load_frames(uri: str, indices: list[int]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    from proxytta_edge.adapters import open_source

    src = open_source(uri)
    return [(f.rgb, f.sparse, f.gt) for f in (src[i] for i in indices)]


def _cache_file(cache_dir: str | Path | None, uri: str) -> Path | None:
    import hashlib

    if cache_dir is None:
        return None
    return Path(cache_dir) / f"{hashlib.sha256(uri.encode()).hexdigest()[:20]}.safetensors"


class FrameBank:
    """Source frames held in memory as uint8 RGB / float32 sparse and gt (a few hundred MB at 240×320),
    read (and sparse-sampled) in parallel worker processes."""

    def __init__(self, uris: list[str], progress: bool = True, workers: int | None = None,
                 cache_dir: str | Path | None = None):
        """`cache_dir`: keep each source's frames there (safetensors, one file per URI), so a resumed training
        run does not render and sparse-sample them again."""
        from concurrent.futures import ProcessPoolExecutor

        from tqdm import tqdm

        from proxytta_edge.adapters import open_source

        self.rgb, self.sparse, self.gt, self.used, self.lengths = [], [], [], [], []
        workers = workers or min(4, os.cpu_count() or 1)
        for uri in uris:
            resolved = resolve_uri(uri)
            if resolved is None:
                continue
            cache = _cache_file(cache_dir, resolved)
            first = len(self.rgb)
            if cache is not None and cache.is_file():
                self._add_cached(cache)
                self.used.append(resolved)
                self.lengths.append(len(self.rgb) - first)
                continue
            n = len(open_source(resolved))
            self.used.append(resolved)
            chunks = [list(range(i, min(i + 16, n))) for i in range(0, n, 16)]
            bar = tqdm(total=n, desc=f"loading {resolved.split('?')[0]}", disable=not progress, leave=False)
            if workers > 1 and len(chunks) > 1:
                with ProcessPoolExecutor(workers) as pool:
                    for frames in pool.map(_load_frames, [resolved] * len(chunks), chunks):
                        self._add(frames, bar)
            else:
                for c in chunks:
                    self._add(_load_frames(resolved, c), bar)
            bar.close()
            self.lengths.append(len(self.rgb) - first)
            if cache is not None:
                self._save_cached(cache, first)
        if not self.rgb:
            raise KitError(f"no training frames from {uris}")

    def _save_cached(self, path: Path, first: int) -> None:
        from safetensors.numpy import save_file

        from proxytta_edge.adapters.atomic import atomic_path

        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            save_file({"rgb": np.stack(self.rgb[first:]), "sparse": np.stack(self.sparse[first:]),
                       "gt": np.stack(self.gt[first:])}, str(tmp))

    def _add_cached(self, path: Path) -> None:
        from safetensors.numpy import load_file

        t = load_file(str(path))
        self.rgb.extend(t["rgb"])
        self.sparse.extend(t["sparse"])
        self.gt.extend(t["gt"])

    def _add(self, frames, bar) -> None:
        for rgb, sp, gt in frames:
            if gt is None:
                raise KitError("training frames need ground truth")
            self.rgb.append(rgb)
            self.sparse.append(sp)
            self.gt.append(gt)
        bar.update(len(frames))

    def __len__(self) -> int:
        return len(self.rgb)

    def offsets(self) -> list[int]:
        return list(np.cumsum([0] + self.lengths[:-1]))

    def frame(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.rgb[k], self.sparse[k], self.gt[k]

    def batch(self, rng: np.random.Generator, n: int, crop: tuple[int, int] | None, drop: float = 0.3,
              sparse_aug: "SparseAugment | None" = None, misalign: float = 0.0
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A random batch of (optionally cropped, flipped) frames. Without `sparse_aug` the stored sparse map loses
        a random share (up to `drop`) of its points; with it, each sample gets its own density and pattern.
        `misalign` > 0 shifts (and sometimes blurs) each colour image against its depth (misregister)."""
        return draw_batch(self, rng, BatchRecipe(n, crop, 0, 0, sparse_aug, misalign, drop=drop))


def evaluate(model: ContractNet, bank: FrameBank, image: str = "real", sparse: str = "real") -> dict[str, float]:
    """Mean metrics over the bank; image/sparse = "null" gives the sensitivity study's (I0, z) and (I, z0).
    Runs in eval mode and gives the model back in the mode it came in (validation between training epochs must
    not leave BatchNorm frozen for the epochs after it)."""
    was_training = {m: m.training for m in model.modules()}
    model.eval()
    try:
        return _evaluate(model, bank, image, sparse)
    finally:
        for m, mode in was_training.items():
            m.training = mode


@torch.no_grad()
def _evaluate(model: ContractNet, bank: FrameBank, image: str, sparse: str) -> dict[str, float]:
    p = model.profile
    device = next(model.parameters()).device
    rows = []
    for rgb, sp, gt in zip(bank.rgb, bank.sparse, bank.gt):
        x, z = to_tensors(rgb, sp, device)
        if image == "null":
            x = model.null_image(x)
        if sparse == "null":
            z = torch.zeros_like(z)
        rows.append(depth_metrics(model(x, z)[0, 0].float().cpu().numpy(), gt, p.eval_min, p.eval_max,
                                  p.bottom_crop))
    return mean_metrics(rows)


class StopTraining(Exception):
    """Raised after the checkpoint `stop_after` names: the run ends there and the same command resumes it."""


@dataclass
class StageRun:
    """What every stage of one run shares: where it runs, its data, its hooks."""

    place: Place
    workers: int = 0
    progress: bool = True
    stop_after: tuple[str, int] | None = None  # (stage, epoch)
    on_step: Callable[[str, int, float], None] | None = None  # (stage, step in the stage, loss): tests, probes
    steps_left: int = 0  # steps of the stages after this one (for the ETA)


class Stage:
    """One source-domain stage: what it trains, its loss, resumable epochs."""

    def __init__(self, name: str, out: Path, cfg: StageConfig, log: Callable[[dict], None]):
        self.name, self.out, self.cfg, self.log = name, out, cfg, log
        self.ckpt = out / "checkpoints" / f"{name}.safetensors"

    def run(self, modules: dict[str, torch.nn.Module], params: list, step_fn: Callable[[int, tuple], torch.Tensor],
            validate: Callable[[], dict[str, float]], seed: int, batches: StepBatches, ctx: StageRun,
            sync_grads: bool = False) -> None:
        """`step_fn(i, batch)`: the loss of step i on its batch (this process's share); `sync_grads`: average the
        gradients over the processes here (modules not wrapped in DistributedDataParallel)."""
        from tqdm import tqdm

        place = ctx.place
        opt = torch.optim.Adam(params, lr=self.cfg.lr)
        total = self.cfg.epochs * self.cfg.steps_per_epoch
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
        scaler = grad_scaler(place)
        trained = [p for g in opt.param_groups for p in g["params"]]
        start_epoch = 0
        if self.ckpt.is_file():
            tensors, meta = load_state(self.ckpt, expect={"stage": self.name})
            for mname, mod in modules.items():
                mod.load_state_dict({k[len(mname) + 1:]: v for k, v in tensors.items() if k.startswith(mname + ".")})
            load_optimizer_tensors(opt, tensors, meta["optimizer"])
            if scaler is not None and "scaler" in meta:
                scaler.load_state_dict(meta["scaler"])
            start_epoch = meta["epoch"]
            sched.last_epoch = start_epoch * self.cfg.steps_per_epoch
            if start_epoch >= self.cfg.epochs:
                return
            if place.main:
                print(f"stage {self.name}: resuming after epoch {start_epoch}")
        spe, offset = self.cfg.steps_per_epoch, seed * 1_000_003
        stream = step_loader(batches, range(start_epoch * spe + offset, total + offset), ctx.workers, place.device)
        try:
            for epoch in range(start_epoch, self.cfg.epochs):
                t0 = time.time()
                bar = tqdm(range(spe), desc=f"stage {self.name} epoch {epoch + 1}/{self.cfg.epochs}", unit="step",
                           disable=not (ctx.progress and place.main))
                losses = []
                for step in bar:
                    i = epoch * spe + step + offset
                    with autocast(place):
                        loss = step_fn(i, next(stream))
                    opt.zero_grad(set_to_none=True)
                    (scaler.scale(loss) if scaler is not None else loss).backward()
                    if sync_grads:
                        average_gradients(place, trained)
                    if scaler is not None:
                        scaler.step(opt)
                        scaler.update()
                    else:
                        opt.step()
                    sched.step()
                    losses.append(float(loss.detach()))
                    if ctx.on_step is not None:
                        ctx.on_step(self.name, epoch * spe + step, losses[-1])
                    rate = (step + 1) * batches.recipe.batch / max(time.time() - t0, 1e-9)
                    bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}", samples_s=f"{rate:.1f}")
                seconds = time.time() - t0
                train_loss = mean_over_ranks(place, float(np.mean(losses)))
                if place.main:
                    val = validate()
                    left = (self.cfg.epochs - epoch - 1) * spe + ctx.steps_left
                    self.log({"stage": self.name, "epoch": epoch + 1, "train_loss": train_loss,
                              "seconds": round(seconds, 1),
                              "samples_per_s": round(spe * batches.recipe.batch / seconds, 2),
                              "eta_s": round(left * seconds / spe, 1), **{f"val_{k}": v for k, v in val.items()}})
                    tensors = {f"{n}.{k}": v.detach().cpu() for n, mod in modules.items()
                               for k, v in mod.state_dict().items()}
                    opt_t, opt_meta = optimizer_tensors(opt)
                    meta = {"stage": self.name, "epoch": epoch + 1, "optimizer": opt_meta}
                    if scaler is not None:
                        meta["scaler"] = scaler.state_dict()
                    save_state(self.ckpt, {**tensors, **{k: v.cpu() for k, v in opt_t.items()}}, meta)
                barrier(place)  # the others wait for rank 0's validation and checkpoint
                if ctx.stop_after == (self.name, epoch + 1):
                    raise StopTraining(f"stopped after stage {self.name} epoch {epoch + 1} (its checkpoint is saved); "
                                       "run the same command again to resume")
        finally:
            stream.close()  # the loader's workers end with the stage, also when it is stopped


def stage0_parameters(model: ContractNet, preset: TrainPreset) -> list:
    """Every parameter at stage0.lr, or (pretrained_lr > 0) two groups: the pretrained layers at their own rate."""
    if preset.pretrained_lr <= 0:
        return list(model.parameters())
    pre = {id(p) for p in model.pretrained_parameters()}
    return [{"params": [p for p in model.parameters() if id(p) in pre], "lr": preset.pretrained_lr},
            {"params": [p for p in model.parameters() if id(p) not in pre]}]


def warm_start(model: torch.nn.Module, model_dir: Path, every: bool = False) -> int:
    """Copy every weight of `model_dir`'s network whose name and shape match into `model` (a warm start: the new
    modules, e.g. the propagation head, keep their initialisation). `every`: all of them must match (the network
    is trained on as it is). Returns how many tensors were copied."""
    from safetensors.torch import load_file

    path = model_dir / "model.safetensors"
    if not path.is_file():
        raise KitError(f"{path}: missing (the preset's `init` names a model folder to start from)")
    own = model.state_dict()
    found = {k: v for k, v in load_file(str(path)).items() if k in own and own[k].shape == v.shape}
    if not found:
        raise KitError(f"{path}: no weight matches the preset's network (a different architecture?)")
    if every and len(found) < len(own):
        missing = sorted(set(own) - set(found))
        raise KitError(f"{path}: stages without stage 0 train this network as it is, but {len(missing)} of its "
                       f"tensors have no match there (e.g. {missing[0]}): another arch or width in [model]?")
    model.load_state_dict(found, strict=False)
    print(f"warm start: {len(found)} of {len(own)} tensors from {model_dir}")
    return len(found)


def stage_recipe(preset: TrainPreset, stage: int, sparse_aug: SparseAugment | None, weights, world: int
                 ) -> BatchRecipe:
    """How stage `stage` (0, 1 = a, 2 = b) draws its batches. Photometric changes in every stage where the preset
    asks for them: in stage b the target sees cameras that differ in colour and exposure, the null-image branch cannot."""
    sampling = preset.sampling if preset.sampling != "auto" else ("per-step" if world == 1 else "per-sample")
    return BatchRecipe(preset.batch, preset.crop, preset.seed, stage, sparse_aug, preset.misalign,
                       photometric=preset.augment or preset.photometric, weights=weights,
                       sampling=sampling)


def open_frames(uris: list[str], weights: tuple[float, ...] | None, loader: str, where: str, progress: bool,
                cache_dir: Path) -> tuple[FrameBank | LazyFrames, tuple[float, ...] | None]:
    """The train sources as a frame store (every one opened first, so a bad URI fails before any work) and their
    weights normalised over the sources in use. `{real}` sources are left out when the real-data folder is not
    there, as in a checkout without ../shared."""
    used, lengths, kept = [], [], []
    for k, uri in enumerate(uris):
        resolved = resolve_uri(uri)
        if resolved is None:
            print(f"{where}: train[{k}] skipped: the real-data folder {REAL_DATA} is not there")
            continue
        lengths.append(source_length(resolved, f"{where}: train[{k}]"))
        used.append(resolved)
        kept.append(k)
    if not used:
        raise KitError(f"{where}: no training frames from {uris}")
    w = None
    if weights is not None:
        total = sum(weights[k] for k in kept)
        w = tuple(weights[k] / total for k in kept)
    if loader == "auto":
        loader = "memory" if sum(lengths) <= MEMORY_FRAMES_MAX else "stream"
    if loader == "memory":
        return FrameBank(used, progress, cache_dir=cache_dir), w
    return LazyFrames(used, lengths), w


def check_val(uris: list[str], where: str) -> None:
    for k, uri in enumerate(uris):
        resolved = resolve_uri(uri)
        if resolved is not None:
            source_length(resolved, f"{where}: val[{k}]")


def train(preset: TrainPreset, out: str | Path, progress: bool = True, run: Any = None,
          stop_after: tuple[str, int] | None = None,
          on_step: Callable[[str, int, float], None] | None = None) -> dict[str, Any] | None:
    """Run the preset's stages (0, a, b); write the model folder; return the figures for the model card (None
    on ranks other than 0 under torchrun). `run`: train_config.RunOptions (device, precision, loader, workers);
    without it, the CPU (the CLI and config files default to device `auto`)."""
    from . import train_dist
    from .train_config import RunOptions, check_preset

    run = run or RunOptions(device="cpu")
    where = f"preset {preset.name}"
    check_preset(preset, where)  # before an hour of stage 0, not after it
    check_val(preset.val, where)
    place = train_dist.start(run.device, run.precision)
    try:
        return _train(preset, Path(out), progress, run, place, StageRun(place, run.workers, progress, stop_after,
                                                                      on_step))
    finally:
        train_dist.stop(place)


def _train(preset: TrainPreset, out: Path, progress: bool, run: Any, place: Place, ctx: StageRun) -> dict | None:
    where = f"preset {preset.name}"
    torch.manual_seed(preset.seed)
    t_start = time.time()
    log_path = out / "train_log.jsonl"

    def log(row: dict) -> None:
        print(json.dumps(row))
        with open(log_path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            from proxytta_edge.adapters.atomic import fsync_file
            fsync_file(fh)

    cache = out / "checkpoints" / "frames"
    train_bank, weights = open_frames(preset.train, preset.train_weights, run.loader, where, progress and place.main,
                                      cache)
    if place.main:
        out.mkdir(parents=True, exist_ok=True)
    val_bank = FrameBank(preset.val, progress and place.main, cache_dir=cache if place.main else None)
    model = build_network(ModelConfig(profile=preset.profile, **preset.model), where=f"preset {preset.name}")
    heads = ProxyHeads(model.proxy_channels, model.cfg.proxy_hidden, model.cfg.proxy_out, model.cfg.tau)
    if preset.init:
        init_dir = resolve_path(preset.init)
        warm_start(model, init_dir, every="0" not in preset.stages)
        if "b" not in preset.stages and (init_dir / "proxy_heads.safetensors").is_file():
            from safetensors.torch import load_file

            heads.load_state_dict(load_file(str(init_dir / "proxy_heads.safetensors")))
    if preset.pretrained_lr > 0:
        if not hasattr(model, "load_pretrained"):
            raise KitError(f"preset {preset.name}: arch '{model.cfg.arch}' has no pretrained layers to load")
        model.load_pretrained()  # a resumed stage loads its checkpoint over them
    model.to(place.device)
    heads.to(place.device)
    sparse_aug = SparseAugment() if preset.augment else None

    def batches(stage: int) -> StepBatches:
        return StepBatches(train_bank, stage_recipe(preset, stage, sparse_aug, weights, place.world), place.rank,
                           place.world)

    def steps_of(*names: str) -> int:
        cfgs = {"0": preset.stage0, "a": preset.stage_a, "b": preset.stage_b}
        return sum(cfgs[n].epochs * cfgs[n].steps_per_epoch for n in names if n in preset.stages)

    def supervised_step(net: torch.nn.Module) -> Callable[[int, tuple], torch.Tensor]:
        return lambda i, batch: supervised_batch_loss(net, batch, preset.loss)

    def validate() -> dict[str, float]:
        """Validation MAE/RMSE, and the MAE with the null image: the gap says how much the image is used."""
        val = evaluate(model, val_bank)
        val["null_image_mae_mm"] = evaluate(model, val_bank, image="null")["mae_mm"]
        return val

    # stage 0: the backbone, with the adaptation layer bypassed (m_φ is inserted after pretraining)
    if "0" in preset.stages:
        real_adapter = model.adapter
        model.adapter = torch.nn.Identity()
        model.train()
        backbone = stage0_parameters(model, preset)
        ctx.steps_left = steps_of("a", "b")
        Stage("0", out, preset.stage0, log).run({"model": model}, backbone, supervised_step(wrap(place, model)),
                                               validate, preset.seed, batches(0), ctx)
        model.adapter = real_adapter
    if preset.adapter_init == "identity" and "a" in preset.stages:
        init_identity(model.adapter)  # stage a starts at stage 0's accuracy (a resumed stage a loads over this)

    # stage a: only m_φ, the rest frozen (BatchNorm in eval mode)
    model.eval()
    model.requires_grad_(False)
    if "a" in preset.stages:
        model.adapter.requires_grad_(True)
        model.adapter.train()
        ctx.steps_left = steps_of("b")
        Stage("a", out, preset.stage_a, log).run({"model": model}, list(model.adapter.parameters()),
                                                 supervised_step(wrap(place, model)), validate, preset.seed,
                                                 batches(1), ctx)
    model.requires_grad_(False)
    model.eval()

    ema = None
    if "b" in preset.stages:
        ema = train_heads(preset, model, heads, val_bank, out, log, batches(2), ctx)
    heads.eval()
    model.eval()
    if not place.main:
        return None
    val = evaluate(model, val_bank)
    trained_heads = "b" in preset.stages or preset.init is not None
    with on_cpu(place, model, heads):
        proxy_val = {"proxy_loss": proxy_loss(model, heads, val_bank)} if trained_heads else None
    figures = {"preset": asdict(preset), "train_frames": len(train_bank), "val_frames": len(val_bank),
               "sources_used": [portable_uri(u) for u in train_bank.used],
               "val_sources_used": [portable_uri(u) for u in val_bank.used],
               "train_frames_per_source": [int(n) for n in np.diff(train_bank.offsets() + [len(train_bank)])],
               "train_weights": list(weights) if weights is not None else None,
               "loader": "memory" if isinstance(train_bank, FrameBank) else "stream", "workers": ctx.workers,
               **place.describe(),
               "val": val, "val_null_image": evaluate(model, val_bank, image="null"),
               "proxy_val": proxy_val, "target_ema": ema,
               "pretrained": model.pretrained_source() if preset.pretrained_lr > 0 else None,
               "train_seconds": round(sum(r.get("seconds", 0.0) for r in _read_log(log_path)), 1),
               "wall_seconds_this_run": round(time.time() - t_start, 1)}
    model.cpu()
    heads.cpu()
    save_model(model, heads if trained_heads else None, out, {"train_summary.json": json.dumps(figures, indent=2)})
    return figures


def train_heads(preset: TrainPreset, model: ContractNet, heads: ProxyHeads, val_bank: FrameBank, out: Path,
                log: Callable[[dict], None], batches: StepBatches, ctx: StageRun) -> dict[str, Any]:
    """Stage b: proxy heads, BYOL between the null-image (online) and real-image (target) features. The target
    projector keeps its own BatchNorm statistics (it sees real-image features, the online projector null-image
    ones); its EMA rate follows BYOL's cosine schedule from τ0 to 1, with τ0 chosen so that the target moves
    well away from its initial weights over the steps actually run (their weight in it ends near e^-3)."""
    steps_b = preset.stage_b.epochs * preset.stage_b.steps_per_epoch
    tau0 = ema_base_rate(model.cfg.tau, steps_b)
    target_init = [p.detach().clone() for p in heads.target_projector.parameters()]

    def byol_step(i: int, batch: tuple) -> torch.Tensor:
        k = i - preset.seed * 1_000_003  # the step within the stage (Stage.run's numbering)
        heads.tau = ema_rate(tau0, k, steps_b)
        if k > 0:
            heads.update_target()  # the EMA follows the previous optimiser step
        heads.train()
        rgb, sp, _gt = batch  # the stage's batch of step i (train_data.StepBatches, stream key 2)
        with torch.no_grad():
            e, e0 = proxy_features(model, rgb, sp)
            q = heads.target(e)
        return loss_proxy(heads.online(e0), q)

    def validate() -> dict[str, float]:
        with on_cpu(ctx.place, model, heads):
            return {"proxy_loss": proxy_loss(model, heads, val_bank)}

    params_b = list(heads.projector.parameters()) + list(heads.predictor.parameters())
    ctx.steps_left = 0
    Stage("b", out, preset.stage_b, log).run({"heads": heads}, params_b, byol_step, validate, preset.seed, batches,
                                             ctx, sync_grads=True)
    moved = target_movement([t.to(ctx.place.device) for t in target_init],
                            list(heads.target_projector.parameters()))
    return {"tau0": tau0, "steps": steps_b, "init_weight_left": init_weight_left(tau0, steps_b), **moved}


def supervised_batch_loss(model: torch.nn.Module, batch: tuple, loss: str) -> torch.Tensor:
    """A supervised step's loss on its batch (the loss in fp32 under mixed precision)."""
    rgb, sp, gt = batch
    return supervised_loss(model(rgb, sp).float(), gt, loss)


def supervised_step_loss(model: ContractNet, bank: FrameBank, preset: TrainPreset, stage: int, step: int,
                         sparse_aug: SparseAugment | None = None) -> torch.Tensor:
    """One supervised step's loss: the step's batch (crops, flips, the preset's colour augmentation) through the
    model, against the ground truth with the preset's loss."""
    rng, gen = step_random(preset.seed, stage, step)
    recipe = stage_recipe(preset, stage, sparse_aug, None, 1)
    return supervised_batch_loss(model, draw_batch(bank, rng, recipe, gen), preset.loss)


def _read_log(path: Path) -> list[dict]:
    """The stages' epoch rows so far (a resumed run adds to them): their `seconds` sum to the training time."""
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


@torch.no_grad()
def proxy_loss(model: ContractNet, heads: ProxyHeads, bank: FrameBank) -> float:
    """The trained BYOL loss ℓproxy (2 − 2·cos, in [0, 4]) between the null-image prediction and the real-image
    target, mean over the bank's frames: the figure the official code's proxy gate (off below 0.3) reads."""
    return proxy_figures(model, heads, bank_frames(bank))["learned"]


def ema_base_rate(tau: float, steps: int, moves: float = 3.0) -> float:
    """The smaller of the configured τ and the τ0 for which the cosine schedule's Σ(1 − τ_k) = (1 − τ0)·steps/2
    reaches `moves` (the initial weights then keep e^-moves of their share)."""
    return min(tau, max(0.5, 1.0 - 2.0 * moves / max(1, steps)))


def ema_rate(tau0: float, k: int, steps: int) -> float:
    """BYOL: τ_k = 1 − (1 − τ0)·(cos(π·k/K) + 1)/2, from τ0 at the first step to 1 at the last."""
    return 1.0 - (1.0 - tau0) * (math.cos(math.pi * min(k, steps) / max(1, steps)) + 1.0) / 2.0


def init_weight_left(tau0: float, steps: int) -> float:
    """The share of the initial target weights left after `steps` EMA updates (Π τ_k)."""
    return float(np.prod([ema_rate(tau0, k, steps) for k in range(1, steps)]))


def target_movement(before: list[torch.Tensor], after: list[torch.Tensor]) -> dict[str, float]:
    """How far the EMA target projector moved: ‖ψ' − ψ'_init‖ / ‖ψ'_init‖ over all its parameters."""
    diff = sum(float((a - b).pow(2).sum()) for a, b in zip(after, before))
    norm = sum(float(b.pow(2).sum()) for b in before)
    return {"target_rel_change": math.sqrt(diff / max(norm, 1e-12))}


def load_presets() -> dict[str, TrainPreset]:
    """The shipped presets: the config files in export/presets (package data)."""
    from .train_config import load_config, preset_names, preset_path

    return {name: load_config(preset_path(name))[0] for name in preset_names()}


def get_preset(name: str, **overrides: Any) -> TrainPreset:
    if name not in PRESETS:
        raise KitError(f"unknown preset '{name}' (known: {', '.join(PRESETS)})")
    return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})


PRESETS: dict[str, TrainPreset] = load_presets()
