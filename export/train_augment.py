"""Training augmentation that makes the image pay: photometric changes the network must be robust to, and a
sparse input whose density and pattern change per sample, so that no fixed interpolation of the sparse points
is good enough and the image has to say where depth edges are.

Sparse patterns, each drawn per sample at a density log-uniform in [min_density, max_density] of the pixels:
- `harris`: Harris corners of the sample's own image, spread out (cv2.goodFeaturesToTrack with the Harris
  response and a minimum distance for the density, topped up with random valid pixels on texture-less images):
  the evaluation protocol's distribution (adapters.sparse.harris_sample) at 1/10 of its cost, which matters
  when every training sample draws its own points;
- `uniform`: valid ground-truth pixels drawn uniformly;
- `lines`: lidar-like scan lines (adapters.sparse.lines_sample), beam count and step chosen for the density;
- `holes`: harris or uniform, then 1–3 elliptical regions emptied (occlusions, absorbing surfaces, a ToF's
  dead zones), so the network also learns to complete far from any measurement.
All values are copied from the ground truth (never interpolated), like adapters.sparse."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from proxytta_edge.adapters.sparse import lines_sample


@dataclass(frozen=True)
class SparseAugment:
    min_density: float = 0.0005
    max_density: float = 0.01
    patterns: tuple[tuple[str, float], ...] = (("harris", 0.45), ("uniform", 0.2), ("lines", 0.15), ("holes", 0.2))

    def __call__(self, rgb: np.ndarray, gt: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        names = [n for n, _ in self.patterns]
        probs = np.array([p for _, p in self.patterns], float)
        kind = names[rng.choice(len(names), p=probs / probs.sum())]
        density = float(np.exp(rng.uniform(np.log(self.min_density), np.log(self.max_density))))
        if kind == "lines":
            return _lines(gt, rng, density)
        base = kind if kind != "holes" else ("harris" if rng.random() < 0.6 else "uniform")
        sp = _corners(rgb, gt, rng, density) if base == "harris" else _uniform(gt, rng, density)
        if kind == "holes":
            sp = sp * ~_ellipses(sp.shape, rng)
        return sp.astype(np.float32, copy=False)


def _corners(rgb: np.ndarray, gt: np.ndarray, rng: np.random.Generator, density: float) -> np.ndarray:
    import cv2

    h, w = gt.shape
    n = max(1, int(round(density * h * w)))
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    spacing = max(2.0, 0.5 / np.sqrt(density))  # half the mean spacing of n evenly spread points
    pts = cv2.goodFeaturesToTrack(gray, maxCorners=n, qualityLevel=0.001, minDistance=spacing,
                                  mask=(gt > 0).astype(np.uint8), useHarrisDetector=True, k=0.04)
    mask = np.zeros((h, w), bool)
    if pts is not None:
        xy = pts.reshape(-1, 2).astype(np.int64)
        mask[xy[:, 1], xy[:, 0]] = True
    short = n - int(mask.sum())
    if short > 0:  # texture-less image: top up with random valid pixels
        free = np.flatnonzero((gt > 0).reshape(-1) & ~mask.reshape(-1))
        if free.size:
            mask.reshape(-1)[rng.choice(free, min(short, free.size), replace=False)] = True
    return np.where(mask & (gt > 0), gt, np.float32(0))


def _uniform(gt: np.ndarray, rng: np.random.Generator, density: float) -> np.ndarray:
    return np.where((rng.random(gt.shape) < density) & (gt > 0), gt, np.float32(0))


def _lines(gt: np.ndarray, rng: np.random.Generator, density: float) -> np.ndarray:
    # density of lines_sample ≈ beams / (step · H): draw the beam count, then the step that gives the density
    h = gt.shape[0]
    beams = int(rng.integers(4, max(5, h // 4)))
    step = max(1, int(round(beams / (density * h))))
    return lines_sample(gt, rng, beams, step)


def _ellipses(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    mask = np.zeros(shape, bool)
    for _ in range(int(rng.integers(1, 4))):
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        ry, rx = rng.uniform(0.1, 0.35) * h, rng.uniform(0.1, 0.35) * w
        mask |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 < 1
    return mask


def photometric(rgb: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Per-sample brightness, contrast, saturation, channel gains, gamma, sensor noise and (10 %) greyscale on
    B×3×H×W images in [0, 1]: cameras differ in all of these, depth does not."""
    b = rgb.shape[0]

    def u(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(b, *shape, 1, 1, generator=gen)

    x = rgb * u(0.6, 1.4, 1)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * u(0.6, 1.4, 1) + mean
    grey = x.mean(dim=1, keepdim=True)
    sat = torch.where(torch.rand(b, 1, 1, 1, generator=gen) < 0.1, torch.zeros(b, 1, 1, 1), u(0.5, 1.5, 1))
    x = (x - grey) * sat + grey
    x = x * u(0.85, 1.15, 3)
    x = x.clamp(0, 1) ** u(0.7, 1.5, 1)
    noise = torch.randn(x.shape, generator=gen) * u(0.0, 0.03, 1) * (torch.rand(b, 1, 1, 1, generator=gen) < 0.4)
    return (x + noise).clamp(0, 1)


def misregister(rgb: np.ndarray, rng: np.random.Generator, max_shift: float, blur_p: float = 0.3) -> np.ndarray:
    """The colour image as a real RGB-D rig delivers it: shifted by up to `max_shift` px against its depth (a
    registration or a shutter-sync error: the fast-rotating TUM fr1/rpy frames are off by ~3 px at 240×320) and,
    with probability `blur_p`, motion-blurred along a random direction (3–9 px). Teaches the network to use image
    edges without trusting their exact pixel."""
    import cv2

    h, w = rgb.shape[:2]
    dx, dy = rng.uniform(-max_shift, max_shift, 2)
    out = cv2.warpAffine(np.ascontiguousarray(rgb), np.float32([[1, 0, dx], [0, 1, dy]]), (w, h),
                         flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if rng.random() < blur_p:
        n = int(rng.integers(3, 10))
        kernel = np.zeros((n, n), np.float32)
        kernel[n // 2, :] = 1.0 / n
        rot = cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), float(rng.uniform(0, 180)), 1.0)
        kernel = cv2.warpAffine(kernel, rot, (n, n))
        out = cv2.filter2D(out, -1, kernel / max(kernel.sum(), 1e-6), borderType=cv2.BORDER_REPLICATE)
    return out
