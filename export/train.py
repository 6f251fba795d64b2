"""Source-domain stages (docs/METHOD.md): stage 0 supervised pretraining of the backbone (m_φ bypassed),
stage a the adaptation layer alone, stage b the proxy heads (BYOL). Each stage is resumable from its
checkpoint, validates after every epoch, and appends to a JSON-lines log."""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from proxytta_edge.adapters.errors import KitError
from proxytta_edge.edge_runtime.metrics import depth_metrics, mean_metrics
from proxytta_edge.edge_runtime.layer import init_identity
from proxytta_edge.edge_runtime.statefile import load_optimizer_tensors, load_state, optimizer_tensors, save_state

from .archs import build_network
from .losses import SUPERVISED_LOSSES, loss_proxy, supervised_loss
from .model import ContractNet, ModelConfig, save_model, to_tensors
from .proxy import ProxyHeads
from .train_augment import SparseAugment, misregister, photometric

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = Path(os.environ.get("PROXYTTA_REAL_DATA", REPO.parent / "shared" / "data" / "real"))


@dataclass
class StageConfig:
    epochs: int
    steps_per_epoch: int
    lr: float


@dataclass
class TrainPreset:
    name: str
    profile: str = "indoor"
    size: tuple[int, int] = (240, 320)
    crop: tuple[int, int] | None = (128, 160)  # random training crops (the net is fully convolutional)
    train: list[str] = field(default_factory=list)  # source URIs; {real} = the shared real-data folder
    val: list[str] = field(default_factory=list)
    batch: int = 8
    stage0: StageConfig = field(default_factory=lambda: StageConfig(8, 250, 2e-3))
    stage_a: StageConfig = field(default_factory=lambda: StageConfig(2, 150, 1e-3))
    stage_b: StageConfig = field(default_factory=lambda: StageConfig(2, 150, 1e-3))
    model: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    augment: bool = False  # photometric + per-sample sparse density/pattern augmentation (SparseAugment)
    photometric: bool = False  # photometric augmentation alone (train_augment.photometric), sparse input as stored
    init: str | None = None  # a model folder (relative to the repository) whose matching weights start stage 0
    misalign: float = 0.0  # > 0: colour shifted up to this many px against depth, sometimes blurred (misregister)
    # how m_φ starts stage a: "kaiming" (the official code: a random conv, which stage a's 150 steps never fully
    # recover: +3.5 to +10.7 % validation MAE over stage 0 in every model trained so far) or "identity"
    adapter_init: str = "kaiming"
    # > 0: the network starts from pretrained weights (its `load_pretrained`, from the shared weights folder) and
    # stage 0 fine-tunes those layers (its `pretrained_parameters`) at this learning rate, the rest at stage0.lr
    pretrained_lr: float = 0.0
    loss: str = "l1l2"  # stage 0's supervised loss (losses.SUPERVISED_LOSSES)


# the real target streams (tum_fr1_rpy_late, tum_fr1_desk, NYU) are never trained on
# every sample draws its own sparse points (SparseAugment), so the bank's own sparse maps are unused: the cheapest
_H1 = "sparse=uniform:0.001"
SOURCE_TRAIN = [f"synthetic:indoor?frames=1600&seed=1&size=240x320&{_H1}",
                f"7scenes:{{real}}/sevenscenes_redkitchen?frames=0:450&size=240x320&{_H1}",
                f"graspnet:{{real}}/realsense_d435?size=240x320&{_H1}"]
SOURCE_VAL = ["synthetic:indoor?frames=24&seed=99&size=240x320&sparse=harris",
              "7scenes:{real}/sevenscenes_redkitchen?frames=460:500:4&size=240x320&sparse=harris"]
GUIDED = {"propagation": 6}
ADAPTER_INITS = ("kaiming", "identity")


def registered(uris: list[str]) -> list[str]:
    """The same sources with 7-Scenes' colour image warped into its depth camera (adapters/readers/sevenscenes.py)."""
    return [u.replace("&size=", "&register=1&size=") if u.startswith("7scenes:") else u for u in uris]


PRESETS: dict[str, TrainPreset] = {
    # the recipe of the shipped models/default: plain EdgeDC, harris 0.5 % with density dropout, no photometric
    # augmentation (its stage b ran before the target projector kept its own BN statistics and the EMA schedule)
    "default": TrainPreset(
        "default",
        train=["synthetic:indoor?frames=1600&seed=1&size=240x320&sparse=harris",
               "7scenes:{real}/sevenscenes_redkitchen?frames=0:450:2&size=240x320&sparse=harris"],
        val=["synthetic:indoor?frames=48&seed=99&size=240x320&sparse=harris",
             "7scenes:{real}/sevenscenes_redkitchen?frames=460:500:4&size=240x320&sparse=harris"]),
    # EdgeDC with image-guided propagation, photometric and sparse-pattern augmentation (models/guided: measured
    # worse than the default on the real targets after this many steps, see its card; not shipped as the default)
    "guided": TrainPreset("guided", train=SOURCE_TRAIN, val=SOURCE_VAL, batch=8,
                          stage0=StageConfig(8, 230, 2e-3), stage_a=StageConfig(1, 100, 1e-3),
                          stage_b=StageConfig(2, 100, 1e-3), model=GUIDED, augment=True),
    # the same recipe in a few minutes: checks that the image matters before a long run
    "smoke": TrainPreset("smoke", train=[f"synthetic:indoor?frames=300&seed=1&size=240x320&{_H1}",
                                         f"7scenes:{{real}}/sevenscenes_redkitchen?frames=0:450:3&size=240x320&{_H1}"],
                         val=["synthetic:indoor?frames=16&seed=99&size=240x320&sparse=harris",
                              "7scenes:{real}/sevenscenes_redkitchen?frames=460:500:8&size=240x320&sparse=harris"],
                         batch=8, stage0=StageConfig(2, 60, 2e-3), stage_a=StageConfig(1, 10, 1e-3),
                         stage_b=StageConfig(1, 20, 1e-3), model=GUIDED, augment=True),
    # MSG-CHN (export/msgchn.py), the paper's lightest backbone, on the same data and augmentation: a short run
    "msgchn": TrainPreset("msgchn", train=SOURCE_TRAIN, val=SOURCE_VAL, batch=8,
                          stage0=StageConfig(3, 150, 2e-3), stage_a=StageConfig(1, 50, 1e-3),
                          stage_b=StageConfig(1, 100, 1e-3), model={"arch": "msgchn", "width": 32}, augment=True),
    # train in simulation, adapt on the robot: the guided recipe on the synthetic domain alone (not run yet)
    "sim2real": TrainPreset("sim2real", train=SOURCE_TRAIN[:1], val=SOURCE_VAL[:1], batch=8,
                            stage0=StageConfig(4, 200, 2e-3), stage_a=StageConfig(1, 100, 1e-3),
                            stage_b=StageConfig(1, 100, 1e-3), model=GUIDED, augment=True),
    # the guided network warm-started from the plain EdgeDC of models/default, on the guided recipe's sources and
    # augmentation (models/camera: uses its image, better on TUM fr1/desk, worse on fr1/rpy and NYU; not shipped)
    "camera": TrainPreset("camera", train=SOURCE_TRAIN,
                          val=SOURCE_VAL, batch=8, stage0=StageConfig(10, 250, 1e-3),
                          stage_a=StageConfig(1, 150, 1e-3), stage_b=StageConfig(2, 150, 1e-3), model=GUIDED,
                          augment=True, init="models/default"),
    # for tests and smoke runs: seconds, not minutes
    "tiny": TrainPreset(
        "tiny", size=(48, 64), crop=None, batch=4,
        train=["synthetic:indoor?frames=16&seed=1&size=48x64&sparse=uniform:0.02"],
        val=["synthetic:indoor?frames=4&seed=99&size=48x64&sparse=uniform:0.02"],
        stage0=StageConfig(3, 10, 3e-3), stage_a=StageConfig(1, 4, 1e-3), stage_b=StageConfig(2, 40, 3e-3),
        model={"width": 8, "proxy_hidden": 32, "proxy_out": 32},
    ),
}


# MobileNet-DC (export/mobilenet_dc.py): the ImageNet MobileNetV2 encoder fine-tuned at a twentieth of the new
# layers' learning rate (so its ImageNet features are kept, not replaced by the kitchen's appearance), m_φ from the
# identity. Registered 7-Scenes colour (two harris samplings of each frame), synthetic scenes and the RealSense
# frame, sparse input as the evaluation samples it (harris 0.5 %, up to 30 % of the points dropped). The colour
# image is augmented as real rigs deliver it (photometric changes, shifted up to 2 px against depth, a third
# motion-blurred), the output is the prior times exp(residual) and the loss L1: what the real streams preferred in
# docs/PRETRAINED.md's recipe table (the L1 + L2 loss on the bounded logit output learned the kitchen's appearance
# and reached 1.7x nearest fill on NYU)
_MDC_7S = "7scenes:{real}/sevenscenes_redkitchen?frames=0:450&register=1&size=240x320&sparse=harris"
PRESETS["mobilenet-dc"] = TrainPreset(
    "mobilenet-dc", train=["synthetic:indoor?frames=400&seed=1&size=240x320&sparse=harris", _MDC_7S,
                           _MDC_7S + "&trial=1", "graspnet:{real}/realsense_d435?size=240x320&sparse=harris"],
    val=registered(SOURCE_VAL), batch=8, stage0=StageConfig(6, 250, 1e-3), stage_a=StageConfig(1, 60, 5e-4),
    stage_b=StageConfig(4, 300, 1e-3),
    model={"arch": "mobilenet-dc", "width": 32, "proxy_hidden": 512, "extra": {"output": "log"}},
    loss="l1", photometric=True, misalign=2.0, adapter_init="identity", pretrained_lr=5e-5)
# the camera recipe on registered 7-Scenes colour: does an image aligned with its depth teach the network to use it?
PRESETS["camera-reg"] = replace(PRESETS["camera"], name="camera-reg", train=registered(SOURCE_TRAIN),
                                val=registered(SOURCE_VAL))
# models/camera trained on: the same steps again on registered colour, m_φ starting as the identity
PRESETS["camera-reg-cont"] = replace(PRESETS["camera-reg"], name="camera-reg-cont", init="models/camera",
                                     adapter_init="identity")
# camera-reg-cont with each colour image shifted up to 2 px against its depth and a third of them motion-blurred
# (what fast-moving real rigs deliver: TUM fr1/rpy is blurred and off by a few px)
PRESETS["camera-reg-robust"] = replace(PRESETS["camera-reg-cont"], name="camera-reg-robust", misalign=2.0)


def resolve_uri(uri: str) -> str | None:
    """Fill in {real}; None when the real-data folder is absent (the stage then trains on the rest)."""
    if "{real}" not in uri:
        return uri
    return uri.replace("{real}", str(REAL_DATA)) if REAL_DATA.is_dir() else None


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
        run does not render and sparse-sample them again (minutes for a few thousand frames on 2 cores)."""
        from concurrent.futures import ProcessPoolExecutor

        from tqdm import tqdm

        from proxytta_edge.adapters import open_source

        self.rgb, self.sparse, self.gt, self.used = [], [], [], []
        workers = workers or min(4, os.cpu_count() or 1)
        for uri in uris:
            resolved = resolve_uri(uri)
            if resolved is None:
                continue
            cache = _cache_file(cache_dir, resolved)
            if cache is not None and cache.is_file():
                self._add_cached(cache)
                self.used.append(resolved)
                continue
            first = len(self.rgb)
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

    def batch(self, rng: np.random.Generator, n: int, crop: tuple[int, int] | None, drop: float = 0.3,
              sparse_aug: "SparseAugment | None" = None, misalign: float = 0.0
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A random batch of (optionally cropped, flipped) frames. Without `sparse_aug` the stored sparse map loses
        a random share (up to `drop`) of its points; with it, each sample gets its own density and pattern.
        `misalign` > 0 shifts (and sometimes blurs) each colour image against its depth (misregister)."""
        idx = rng.integers(0, len(self), n)
        rgbs, sps, gts = [], [], []
        for i in idx:
            rgb, sp, gt = self.rgb[i], self.sparse[i], self.gt[i]
            if crop is not None:
                y = rng.integers(0, rgb.shape[0] - crop[0] + 1)
                x = rng.integers(0, rgb.shape[1] - crop[1] + 1)
                sl = (slice(y, y + crop[0]), slice(x, x + crop[1]))
                rgb, sp, gt = rgb[sl], sp[sl], gt[sl]
            if rng.random() < 0.5:
                rgb, sp, gt = rgb[:, ::-1], sp[:, ::-1], gt[:, ::-1]
            if sparse_aug is not None:
                sp = sparse_aug(rgb, gt, rng)  # the sensor's points come from the true image, before misalignment
            else:
                sp = sp * (rng.random(sp.shape) >= rng.uniform(0, drop))  # density augmentation
            if misalign > 0:
                rgb = misregister(rgb, rng, misalign)
            rgbs.append(rgb)
            sps.append(sp)
            gts.append(gt)
        rgb_t, sp_t = to_tensors(np.ascontiguousarray(np.stack(rgbs)), np.ascontiguousarray(np.stack(sps)))
        return rgb_t, sp_t, torch.as_tensor(np.ascontiguousarray(np.stack(gts)))[:, None]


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
    rows = []
    for rgb, sp, gt in zip(bank.rgb, bank.sparse, bank.gt):
        x, z = to_tensors(rgb, sp)
        if image == "null":
            x = model.null_image(x)
        if sparse == "null":
            z = torch.zeros_like(z)
        rows.append(depth_metrics(model(x, z)[0, 0].numpy(), gt, p.eval_min, p.eval_max, p.bottom_crop))
    return mean_metrics(rows)


class Stage:
    """One source-domain stage: what it trains, its loss, resumable epochs."""

    def __init__(self, name: str, out: Path, cfg: StageConfig, log: Callable[[dict], None]):
        self.name, self.out, self.cfg, self.log = name, out, cfg, log
        self.ckpt = out / "checkpoints" / f"{name}.safetensors"

    def run(self, modules: dict[str, torch.nn.Module], params: list[torch.nn.Parameter],
            step_fn: Callable[[int], torch.Tensor], validate: Callable[[], dict[str, float]], seed: int) -> None:
        from tqdm import tqdm

        opt = torch.optim.Adam(params, lr=self.cfg.lr)
        total = self.cfg.epochs * self.cfg.steps_per_epoch
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
        start_epoch = 0
        if self.ckpt.is_file():
            tensors, meta = load_state(self.ckpt, expect={"stage": self.name})
            for mname, mod in modules.items():
                mod.load_state_dict({k[len(mname) + 1:]: v for k, v in tensors.items() if k.startswith(mname + ".")})
            load_optimizer_tensors(opt, tensors, meta["optimizer"])
            start_epoch = meta["epoch"]
            sched.last_epoch = start_epoch * self.cfg.steps_per_epoch
            if start_epoch >= self.cfg.epochs:
                return
            print(f"stage {self.name}: resuming after epoch {start_epoch}")
        for epoch in range(start_epoch, self.cfg.epochs):
            t0 = time.time()
            bar = tqdm(range(self.cfg.steps_per_epoch), desc=f"stage {self.name} epoch {epoch + 1}/{self.cfg.epochs}")
            losses = []
            for step in bar:
                loss = step_fn(epoch * self.cfg.steps_per_epoch + step + seed * 1_000_003)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                losses.append(float(loss.detach()))
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
            val = validate()
            self.log({"stage": self.name, "epoch": epoch + 1, "train_loss": float(np.mean(losses)),
                      "seconds": round(time.time() - t0, 1), **{f"val_{k}": v for k, v in val.items()}})
            tensors = {f"{n}.{k}": v for n, mod in modules.items() for k, v in mod.state_dict().items()}
            opt_t, opt_meta = optimizer_tensors(opt)
            save_state(self.ckpt, {**tensors, **opt_t}, {"stage": self.name, "epoch": epoch + 1, "optimizer": opt_meta})


def stage0_parameters(model: ContractNet, preset: TrainPreset) -> list:
    """Every parameter at stage0.lr, or (pretrained_lr > 0) two groups: the pretrained layers at their own rate."""
    if preset.pretrained_lr <= 0:
        return list(model.parameters())
    pre = {id(p) for p in model.pretrained_parameters()}
    return [{"params": [p for p in model.parameters() if id(p) in pre], "lr": preset.pretrained_lr},
            {"params": [p for p in model.parameters() if id(p) not in pre]}]


def warm_start(model: torch.nn.Module, model_dir: Path) -> int:
    """Copy every weight of `model_dir`'s network whose name and shape match into `model` (a warm start: the new
    modules, e.g. the propagation head, keep their initialisation). Returns how many tensors were copied."""
    from safetensors.torch import load_file

    path = model_dir / "model.safetensors"
    if not path.is_file():
        raise KitError(f"{path}: missing (the preset's `init` names a model folder to start from)")
    own = model.state_dict()
    found = {k: v for k, v in load_file(str(path)).items() if k in own and own[k].shape == v.shape}
    if not found:
        raise KitError(f"{path}: no weight matches the preset's network (a different architecture?)")
    model.load_state_dict(found, strict=False)
    print(f"warm start: {len(found)} of {len(own)} tensors from {model_dir}")
    return len(found)


def train(preset: TrainPreset, out: str | Path, progress: bool = True) -> dict[str, Any]:
    """Run stages 0, a, b; write the model folder; return the figures for the model card."""
    if preset.adapter_init not in ADAPTER_INITS:  # before an hour of stage 0, not after it
        raise KitError(f"preset {preset.name}: adapter_init '{preset.adapter_init}' is not one of {ADAPTER_INITS}")
    if preset.loss not in SUPERVISED_LOSSES:
        raise KitError(f"preset {preset.name}: loss '{preset.loss}' is not one of {SUPERVISED_LOSSES}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(preset.seed)
    t_start = time.time()
    log_path = out / "train_log.jsonl"

    def log(row: dict) -> None:
        print(json.dumps(row))
        with open(log_path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            os.fsync(fh.fileno())

    train_bank = FrameBank(preset.train, progress, cache_dir=out / "checkpoints" / "frames")
    val_bank = FrameBank(preset.val, progress, cache_dir=out / "checkpoints" / "frames")
    model = build_network(ModelConfig(profile=preset.profile, **preset.model), where=f"preset {preset.name}")
    heads = ProxyHeads(model.proxy_channels, model.cfg.proxy_hidden, model.cfg.proxy_out, model.cfg.tau)
    if preset.init:
        warm_start(model, REPO / preset.init)
    if preset.pretrained_lr > 0:
        if not hasattr(model, "load_pretrained"):
            raise KitError(f"preset {preset.name}: arch '{model.cfg.arch}' has no pretrained layers to load")
        model.load_pretrained()  # a resumed stage loads its checkpoint over them
    sparse_aug = SparseAugment() if preset.augment else None

    def supervised_step(stage: int) -> Callable[[int], torch.Tensor]:
        return lambda i: supervised_step_loss(model, train_bank, preset, stage, i, sparse_aug)

    def validate() -> dict[str, float]:
        """Validation MAE/RMSE, and the MAE with the null image: the gap says how much the image is used."""
        val = evaluate(model, val_bank)
        val["null_image_mae_mm"] = evaluate(model, val_bank, image="null")["mae_mm"]
        return val

    # stage 0: the backbone, with the adaptation layer bypassed (m_φ is inserted after pretraining)
    real_adapter = model.adapter
    model.adapter = torch.nn.Identity()
    model.train()
    backbone = stage0_parameters(model, preset)
    Stage("0", out, preset.stage0, log).run({"model": model}, backbone, supervised_step(0), validate,
                                           preset.seed)
    model.adapter = real_adapter
    if preset.adapter_init == "identity":
        init_identity(model.adapter)  # stage a starts at stage 0's accuracy (a resumed stage a loads over this)

    # stage a: only m_φ, the rest frozen (BatchNorm in eval mode)
    model.eval()
    model.requires_grad_(False)
    model.adapter.requires_grad_(True)
    model.adapter.train()
    Stage("a", out, preset.stage_a, log).run({"model": model}, list(model.adapter.parameters()), supervised_step(1),
                                             validate, preset.seed)
    model.requires_grad_(False)
    model.eval()

    # stage b: proxy heads, BYOL between the null-image (online) and real-image (target) features. The target
    # projector keeps its own BatchNorm statistics (it sees real-image features, the online projector null-image
    # ones); its EMA rate follows BYOL's cosine schedule from τ0 to 1, with τ0 chosen so that the target moves
    # well away from its initial weights over the steps actually run (their weight in it ends near e^-3).
    steps_b = preset.stage_b.epochs * preset.stage_b.steps_per_epoch
    tau0 = ema_base_rate(model.cfg.tau, steps_b)
    target_init = [p.detach().clone() for p in heads.target_projector.parameters()]

    def byol_step(i: int) -> torch.Tensor:
        from .proxy_train import ByolSchedule, byol_loss

        return byol_loss(model, heads, train_bank, preset, i, ByolSchedule(tau0, steps_b), ema_rate, step_random,
                         sparse_aug)

    params_b = list(heads.projector.parameters()) + list(heads.predictor.parameters())
    Stage("b", out, preset.stage_b, log).run({"heads": heads}, params_b, byol_step,
                                             lambda: {"proxy_loss": proxy_loss(model, heads, val_bank)}, preset.seed)
    moved = target_movement(target_init, list(heads.target_projector.parameters()))
    ema = {"tau0": tau0, "steps": steps_b, "init_weight_left": init_weight_left(tau0, steps_b), **moved}
    heads.eval()
    model.eval()
    val = evaluate(model, val_bank)
    figures = {"preset": asdict(preset), "train_frames": len(train_bank), "val_frames": len(val_bank),
               "sources_used": train_bank.used, "val_sources_used": val_bank.used,
               "val": val, "val_null_image": evaluate(model, val_bank, image="null"),
               "proxy_val": {"proxy_loss": proxy_loss(model, heads, val_bank)}, "target_ema": ema,
               "pretrained": model.pretrained_source() if preset.pretrained_lr > 0 else None,
               "train_seconds": round(sum(r.get("seconds", 0.0) for r in _read_log(log_path)), 1),
               "wall_seconds_this_run": round(time.time() - t_start, 1)}
    save_model(model, heads, out, {"train_summary.json": json.dumps(figures, indent=2)})
    return figures


def supervised_step_loss(model: ContractNet, bank: FrameBank, preset: TrainPreset, stage: int, step: int,
                         sparse_aug: SparseAugment | None = None) -> torch.Tensor:
    """One supervised step's loss: the step's batch (crops, flips, the preset's colour augmentation) through the
    model, against the ground truth with the preset's loss."""
    rng, gen = step_random(preset.seed, stage, step)
    rgb, sp, gt = bank.batch(rng, preset.batch, preset.crop, sparse_aug=sparse_aug, misalign=preset.misalign)
    if preset.augment or preset.photometric:
        rgb = photometric(rgb, gen)
    return supervised_loss(model(rgb, sp), gt, preset.loss)


def step_random(seed: int, stage: int, step: int) -> tuple[np.random.Generator, torch.Generator]:
    """The random streams of one training step, a function of (seed, stage, step) alone: a resumed stage draws the
    batches the uninterrupted run would have drawn, never its first epoch's again."""
    rng = np.random.default_rng([seed, stage, step])
    return rng, torch.Generator().manual_seed(int(rng.integers(2**62)))


def _read_log(path: Path) -> list[dict]:
    """The stages' epoch rows so far (a resumed run adds to them): their `seconds` sum to the training time."""
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


@torch.no_grad()
def proxy_loss(model: ContractNet, heads: ProxyHeads, bank: FrameBank) -> float:
    """The trained BYOL loss ℓproxy (2 − 2·cos, in [0, 4]) between the null-image prediction and the real-image
    target, mean over the bank's frames: the figure the official code's proxy gate (off below 0.3) reads."""
    from .proxy_train import bank_frames, proxy_figures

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


def get_preset(name: str, **overrides: Any) -> TrainPreset:
    if name not in PRESETS:
        raise KitError(f"unknown preset '{name}' (known: {', '.join(PRESETS)})")
    return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})
