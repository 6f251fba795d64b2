"""Training data: the frames of the sources (held in memory or read lazily from disk) and the stream of steps a
DataLoader's workers turn into batches.

A step's batch is a function of (seed, stage, step) alone, so a resumed run draws what the uninterrupted one drew,
whichever process or worker makes it. Two ways to draw it (`sampling`):
- `per-step`: one random stream per step, consumed sample after sample (the kit's original stream, which the
  shipped presets were trained with);
- `per-sample`: one stream per (step, sample), so that each of W processes draws only its own B/W samples of the
  global batch and the global batch is the same for any W (what torchrun needs).
Sources can carry weights: the share of the batch's samples drawn from each (without weights, every frame is
drawn equally often)."""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterator, Protocol

import numpy as np
import torch

from proxytta_edge.adapters.errors import KitError

from .model import to_tensors
from .train_augment import SparseAugment, misregister, photometric

SAMPLINGS = ("auto", "per-step", "per-sample")
LOADERS = ("auto", "memory", "stream")
# auto: frames held in memory up to this many (reading them once beats re-reading and re-sampling them every
# step on small sets; above it, memory would grow with the data: docs/TRAINING.md has the figures)
MEMORY_FRAMES_MAX = 2000

Sample = tuple[np.ndarray, np.ndarray, np.ndarray]  # rgb H×W×3 uint8, sparse H×W float32, gt H×W float32


class FrameStore(Protocol):
    used: list[str]

    def __len__(self) -> int: ...

    def frame(self, k: int) -> Sample: ...

    def offsets(self) -> list[int]: ...


def source_length(uri: str, where: str) -> int:
    """How many frames a source holds: opening it checks the URI; a one-line KitError names `where`."""
    from proxytta_edge.adapters import open_source

    try:
        src = open_source(uri)
        n = len(src)
    except KitError as exc:
        raise KitError(f"{where}: {exc}") from None
    except (OSError, ValueError, TypeError) as exc:
        raise KitError(f"{where}: cannot read source '{uri}' ({type(exc).__name__}: {exc})") from None
    if n == 0:
        raise KitError(f"{where}: source '{uri}' holds no frames")
    return n


class LazyFrames:
    """The sources' frames read on demand: each process (a DataLoader worker) opens the sources on its first read,
    so memory does not grow with the number of frames."""

    def __init__(self, uris: list[str], lengths: list[int]):
        self.used = list(uris)
        self.lengths = list(lengths)
        self._sources: list | None = None
        self._pid = None

    def __getstate__(self) -> dict:
        return {"used": self.used, "lengths": self.lengths, "_sources": None, "_pid": None}

    def __len__(self) -> int:
        return sum(self.lengths)

    def offsets(self) -> list[int]:
        return list(np.cumsum([0] + self.lengths[:-1]))

    def frame(self, k: int) -> Sample:
        from proxytta_edge.adapters import open_source

        if self._sources is None or self._pid != os.getpid():  # opened again after a fork: no shared handles
            self._sources = [open_source(u) for u in self.used]
            self._pid = os.getpid()
        s = int(np.searchsorted(np.cumsum(self.lengths), k, side="right"))
        f = self._sources[s][k - int(sum(self.lengths[:s]))]
        if f.gt is None:
            raise KitError(f"{self.used[s]} frame {f.index}: training frames need ground truth")
        return f.rgb, f.sparse, f.gt


@dataclass(frozen=True)
class BatchRecipe:
    """How a stage's batches are drawn: batch size (global), crop, the augmentations, the random key."""

    batch: int
    crop: tuple[int, int] | None
    seed: int
    stage: int  # the random stream's stage key (0, 1 = a, 2 = b)
    sparse_aug: SparseAugment | None = None
    misalign: float = 0.0
    photometric: bool = False
    drop: float = 0.3
    weights: tuple[float, ...] | None = None  # per source, normalised; None: every frame equally often
    sampling: str = "per-step"


def draw_indices(rng: np.random.Generator, n: int, store: FrameStore, weights: tuple[float, ...] | None) -> np.ndarray:
    if weights is None:
        return rng.integers(0, len(store), n)
    lengths = np.diff(store.offsets() + [len(store)])
    src = rng.choice(len(weights), n, p=np.asarray(weights))
    return np.asarray(store.offsets())[src] + rng.integers(0, lengths[src])


def augment_sample(sample: Sample, rng: np.random.Generator, recipe: BatchRecipe) -> Sample:
    """One sample's crop, flip, sparse augmentation and colour misregistration, in the stream's order."""
    rgb, sp, gt = sample
    crop = recipe.crop
    if crop is not None:
        y = rng.integers(0, rgb.shape[0] - crop[0] + 1)
        x = rng.integers(0, rgb.shape[1] - crop[1] + 1)
        sl = (slice(y, y + crop[0]), slice(x, x + crop[1]))
        rgb, sp, gt = rgb[sl], sp[sl], gt[sl]
    if rng.random() < 0.5:
        rgb, sp, gt = rgb[:, ::-1], sp[:, ::-1], gt[:, ::-1]
    if recipe.sparse_aug is not None:
        sp = recipe.sparse_aug(rgb, gt, rng)  # the sensor's points come from the true image, before misalignment
    else:
        sp = sp * (rng.random(sp.shape) >= rng.uniform(0, recipe.drop))  # density augmentation
    if recipe.misalign > 0:
        rgb = misregister(rgb, rng, recipe.misalign)
    return rgb, sp, gt


def stack(samples: list[Sample]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    rgb_t, sp_t = to_tensors(np.ascontiguousarray(np.stack([s[0] for s in samples])),
                             np.ascontiguousarray(np.stack([s[1] for s in samples])))
    return rgb_t, sp_t, torch.as_tensor(np.ascontiguousarray(np.stack([s[2] for s in samples])))[:, None]


def step_random(seed: int, stage: int, step: int) -> tuple[np.random.Generator, torch.Generator]:
    """The random streams of one training step, a function of (seed, stage, step) alone: a resumed stage draws the
    batches the uninterrupted run would have drawn, never its first epoch's again."""
    rng = np.random.default_rng([seed, stage, step])
    return rng, torch.Generator().manual_seed(int(rng.integers(2**62)))


def draw_batch(store: FrameStore, rng: np.random.Generator, recipe: BatchRecipe,
               gen: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The per-step stream: indices, then every sample's augmentation from one generator; photometric changes
    (recipe.photometric) on the whole batch from `gen`."""
    idx = draw_indices(rng, recipe.batch, store, recipe.weights)
    rgb, sp, gt = stack([augment_sample(store.frame(int(i)), rng, recipe) for i in idx])
    if recipe.photometric:
        rgb = photometric(rgb, gen)
    return rgb, sp, gt


def sample_of_step(store: FrameStore, recipe: BatchRecipe, step: int, j: int) -> tuple[Sample, torch.Generator]:
    """The per-sample stream: sample j of step `step`, from its own generator."""
    rng = np.random.default_rng([recipe.seed, recipe.stage, step, j])
    gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
    k = int(draw_indices(rng, 1, store, recipe.weights)[0])
    return augment_sample(store.frame(k), rng, recipe), gen


class StepBatches(torch.utils.data.Dataset):
    """Item `step` = this rank's share of that step's batch (CPU tensors). DataLoader workers call it with the
    step numbers of a sampler, so a batch is made in a worker, lazily, and the same whatever the worker."""

    def __init__(self, store: FrameStore, recipe: BatchRecipe, rank: int = 0, world: int = 1):
        if recipe.batch % world:
            raise KitError(f"batch {recipe.batch} does not split over {world} processes (choose a multiple)")
        if world > 1 and recipe.sampling == "per-step":
            raise KitError("sampling 'per-step' draws a batch from one stream and cannot split it over processes: "
                           "use sampling = \"per-sample\" (or \"auto\") under torchrun")
        self.store, self.recipe, self.rank, self.world = store, recipe, rank, world

    def __getitem__(self, step: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        r = self.recipe
        if r.sampling == "per-step":
            rng, gen = step_random(r.seed, r.stage, step)
            return draw_batch(self.store, rng, r, gen)
        share = r.batch // self.world
        drawn = [sample_of_step(self.store, r, step, j) for j in range(self.rank * share, (self.rank + 1) * share)]
        rgb, sp, gt = stack([s for s, _ in drawn])
        if r.photometric:
            rgb = torch.cat([photometric(rgb[i:i + 1], g) for i, (_, g) in enumerate(drawn)])
        return rgb, sp, gt

    def __len__(self) -> int:  # steps are addressed by number, not enumerated
        return 2**62


def step_loader(batches: StepBatches, steps: range, workers: int, device: torch.device) -> Iterator:
    """The batches of `steps` in order, made by `workers` DataLoader processes (0: in this process), on `device`."""
    if workers:
        import cv2

        # OpenCV's thread pool does not survive a fork: a worker forked while it exists hangs in its first cv2
        # call. One thread here (before the fork) leaves no pool behind; the workers are the parallelism.
        cv2.setNumThreads(1)
    loader = torch.utils.data.DataLoader(
        batches, batch_size=None, sampler=steps, num_workers=workers, pin_memory=device.type == "cuda",
        prefetch_factor=4 if workers else None)
    for rgb, sp, gt in loader:
        yield (rgb.to(device, non_blocking=True), sp.to(device, non_blocking=True), gt.to(device, non_blocking=True))
