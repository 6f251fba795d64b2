"""A training recipe (TrainPreset): what a config file holds (export/train_config.py reads it, key for key;
export/presets/*.toml are the shipped ones), and how its paths resolve."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]  # the checkout, or the installed package
REAL_DATA = Path(os.environ.get("PROXYTTA_REAL_DATA", REPO.parent / "shared" / "data" / "real"))


@dataclass
class StageConfig:
    epochs: int
    steps_per_epoch: int
    lr: float


@dataclass
class TrainPreset:
    """A training recipe: what a config file (train_config, docs/TRAINING.md) holds, key for key."""

    name: str
    profile: str = "indoor"
    size: tuple[int, int] = (240, 320)
    crop: tuple[int, int] | None = (128, 160)  # random training crops (the net is fully convolutional)
    train: list[str] = field(default_factory=list)  # source URIs; {real} = the shared real-data folder
    val: list[str] = field(default_factory=list)
    batch: int = 8  # the global batch (split over the processes under torchrun)
    stage0: StageConfig = field(default_factory=lambda: StageConfig(8, 250, 2e-3))
    stage_a: StageConfig = field(default_factory=lambda: StageConfig(2, 150, 1e-3))
    stage_b: StageConfig = field(default_factory=lambda: StageConfig(2, 150, 1e-3))
    model: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    augment: bool = False  # photometric + per-sample sparse density/pattern augmentation (SparseAugment)
    photometric: bool = False  # photometric augmentation alone (train_augment.photometric), sparse input as stored
    # a model folder whose matching weights start the network: with stage 0 a warm start, without it (stages
    # a, b) the network as it is (the preparation of someone else's backbone)
    init: str | None = None
    misalign: float = 0.0  # > 0: colour shifted up to this many px against depth, sometimes blurred (misregister)
    # how m_φ starts stage a: "kaiming" (the official code's random conv) or "identity" (stage 0's accuracy)
    adapter_init: str = "kaiming"
    # > 0: the network starts from pretrained weights (its `load_pretrained`, from the shared weights folder) and
    # stage 0 fine-tunes those layers (its `pretrained_parameters`) at this learning rate, the rest at stage0.lr
    pretrained_lr: float = 0.0
    loss: str = "l1l2"  # stage 0's supervised loss (losses.SUPERVISED_LOSSES)
    stages: tuple[str, ...] = ("0", "a", "b")  # the stages to run, in this order
    train_weights: tuple[float, ...] | None = None  # each train source's share of the samples (None: per frame)
    sampling: str = "auto"  # train_data: per-step | per-sample | auto (per-step in one process)


ADAPTER_INITS = ("kaiming", "identity")


def resolve_uri(uri: str) -> str | None:
    """Fill in {real} and {repo}; None when the real-data folder is absent (the stage then trains on the rest)."""
    uri = uri.replace("{repo}", str(REPO))
    if "{real}" not in uri:
        return uri
    return uri.replace("{real}", str(REAL_DATA)) if REAL_DATA.is_dir() else None


def resolve_path(path: str) -> Path:
    """A config's folder path: {repo} filled in; a relative path from the current folder, else from the kit's
    folder (where the presets' models/ live, in a checkout and in an installed package alike)."""
    p = Path(path.replace("{repo}", str(REPO)))
    if p.is_absolute() or p.exists():
        return p
    return REPO / p
