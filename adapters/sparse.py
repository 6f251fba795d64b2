"""Sparse-depth samplers (dense depth → a sparse map) and the sparse-point outlier filter.

Every sampler returns a float32 H×W map whose nonzero values are copied exactly from the dense depth at
valid pixels (never interpolated); 0 means no measurement. Specs (`make_sampler`):

- `harris` / `harris:N` — the paper's indoor protocol (NYUv2/ScanNet): `cv2.cornerHarris(gray, blockSize=5,
  ksize=3, k=0.04)` masked to valid depth, then `MiniBatchKMeans(n_clusters=N)` on the candidate pixel
  coordinates, and one real pixel per cluster: the candidate nearest the cluster centre. N defaults to
  round(0.005·H·W) (~0.5 %, like VIO corners).
  Decision on the response sign: the official code sorts the Harris response ascending, so it really takes the
  most *negative* responses (edges). We take the strongest *positive* responses (true corners), as a VIO front
  end tracks: the 3×3 local maxima of the response (non-maximum suppression, so one corner blob gives one
  candidate instead of a clump of ~25 pixels), the top 4·N of them by response among valid pixels. When fewer
  than 4·N such peaks exist (flat, texture-less images) the candidates are filled up with random valid pixels,
  so the clusters still cover the image and the count stays close to N. Clustering uses `init="random"`,
  `n_init=1`, 3 epochs, one thread and a `random_state` drawn from the rng, so a given rng gives a given map.
  Ties in the response are broken in a random (rng) order, not by pixel position.
  Measured with `OMP_NUM_THREADS=1 taskset -c 1 python tools/source_speed.py --sampler harris` (480×640 synthetic frame,
  N=1536): ~90 ms on one core, ≥ 0.98·N points, mean nearest-neighbour spacing ~9 px (without the
  suppression: ~170 ms and ~3 px, i.e. clumps).
- `uniform:FRACTION` — round(FRACTION·#valid) valid pixels drawn without replacement.
- `lines:BEAMS[:STEP]` — lidar-like: BEAMS horizontal scan lines evenly spread over the rows with a random row
  phase; every valid pixel on a line is kept, thinned along the line to every STEP-th column (random column
  phase). STEP defaults to max(1, round(0.4·H/BEAMS)): a 64-beam lidar (HDL-64E) has ~0.4° between beams and
  ~0.17° azimuth resolution, so points along a beam are ~0.4× as far apart as the beams themselves.
- `native` / `keep` is not a sampler: it tells a reader to keep its own sparse map, so it raises here.

`remove_outliers` is the numpy reference of the official filter (a torch port lives elsewhere).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

Sampler = Callable[[np.ndarray, np.ndarray, np.random.Generator], np.ndarray]

HARRIS_DENSITY = 0.005  # default harris point count as a fraction of the image
HARRIS_CANDIDATES = 4  # corner candidates (response peaks) per requested point
KMEANS_MAX_ITER = 3  # epochs over the candidates; keeps 480×640 near 100 ms on one core
LIDAR_STEP_RATIO = 0.4  # HDL-64E azimuth resolution / beam spacing (0.17° / 0.42°)

_SPECS = "harris, harris:N, uniform:FRACTION, lines:BEAMS[:STEP]"


def make_sampler(spec: str) -> Sampler:
    """Parse a sampler spec (see the module docstring) into `sampler(dense, rgb, rng) -> sparse`."""
    if not isinstance(spec, str):
        raise ValueError(f"sparse sampler spec must be a string, got {type(spec).__name__}")
    name, _, arg = spec.strip().lower().partition(":")
    if name in ("native", "keep"):
        raise ValueError(f"'{spec}' is not a sampler: it means the reader keeps its own sparse map "
                         f"(samplers: {_SPECS})")
    if name == "harris":
        n = None if arg == "" else _positive_int(spec, arg, "N")
        return lambda dense, rgb, rng: harris_sample(dense, rgb, rng, n)
    if name == "uniform":
        try:
            frac = float(arg)
        except ValueError:
            raise ValueError(f"bad sparse spec '{spec}': expected uniform:FRACTION with 0 < FRACTION <= 1") from None
        if not 0 < frac <= 1:
            raise ValueError(f"bad sparse spec '{spec}': FRACTION must be in (0, 1], got {frac}")
        return lambda dense, rgb, rng: uniform_sample(dense, rng, frac)
    if name == "lines":
        parts = arg.split(":") if arg else []
        if len(parts) not in (1, 2):
            raise ValueError(f"bad sparse spec '{spec}': expected lines:BEAMS or lines:BEAMS:STEP")
        beams = _positive_int(spec, parts[0], "BEAMS")
        step = _positive_int(spec, parts[1], "STEP") if len(parts) == 2 else None
        return lambda dense, rgb, rng: lines_sample(dense, rng, beams, step)
    raise ValueError(f"unknown sparse sampler spec '{spec}' (expected one of: {_SPECS}, or native)")


def _positive_int(spec: str, text: str, what: str) -> int:
    try:
        val = int(text)
    except ValueError:
        raise ValueError(f"bad sparse spec '{spec}': {what} must be a positive integer, got '{text}'") from None
    if val <= 0:
        raise ValueError(f"bad sparse spec '{spec}': {what} must be a positive integer, got {val}")
    return val


def _check_dense(dense: np.ndarray) -> np.ndarray:
    if not isinstance(dense, np.ndarray) or dense.ndim != 2:
        raise ValueError(f"dense depth must be an H×W array, got shape {getattr(dense, 'shape', type(dense))}")
    return dense.astype(np.float32, copy=False)


def _scatter(dense: np.ndarray, flat_idx: np.ndarray) -> np.ndarray:
    out = np.zeros(dense.shape, np.float32)
    out.reshape(-1)[flat_idx] = dense.reshape(-1)[flat_idx]
    return out


def _valid_flat(dense: np.ndarray) -> np.ndarray:
    return np.flatnonzero((dense > 0) & np.isfinite(dense))


def harris_sample(dense: np.ndarray, rgb: np.ndarray, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Harris corner candidates clustered with MiniBatchKMeans into ≤ n points (see the module docstring)."""
    import cv2
    from sklearn.cluster import MiniBatchKMeans
    from threadpoolctl import threadpool_limits

    dense = _check_dense(dense)
    h, w = dense.shape
    if rgb is None or rgb.shape[:2] != (h, w):
        raise ValueError(f"harris needs the H×W×3 rgb image of the depth's size {(h, w)}, "
                         f"got {getattr(rgb, 'shape', None)}")
    n = max(1, int(round(HARRIS_DENSITY * h * w))) if n is None else n
    valid = _valid_flat(dense)
    if valid.size <= n:
        return _scatter(dense, valid)
    gray = rgb if rgb.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    full = cv2.cornerHarris(np.float32(gray), blockSize=5, ksize=3, k=0.04)
    peak = full >= cv2.dilate(full, np.ones((3, 3), np.uint8))  # 3×3 non-maximum suppression: one per corner
    resp = full.reshape(-1)[valid]
    m = min(valid.size, HARRIS_CANDIDATES * n)
    positive = rng.permutation(np.flatnonzero((resp > 0) & peak.reshape(-1)[valid]))  # random order breaks ties
    if positive.size >= m:
        top = positive[np.argpartition(-resp[positive], m - 1)[:m]]
    else:  # too few corners: fill up with random valid pixels so clusters still cover the image
        rest = np.setdiff1d(np.arange(valid.size), positive, assume_unique=True)
        top = np.concatenate([positive, rng.choice(rest, m - positive.size, replace=False)])
    cand = np.sort(valid[top])  # sorted so the result does not depend on argpartition's order
    xy = np.stack([cand % w, cand // w], axis=1).astype(np.float32)
    km = MiniBatchKMeans(n_clusters=n, n_init=1, max_iter=KMEANS_MAX_ITER, init="random",
                         batch_size=max(1024, 2 * n), random_state=int(rng.integers(2**31 - 1)))
    with threadpool_limits(limits=1, user_api="openmp"):  # busy cores made OpenMP k-means 4–8× slower here
        labels = km.fit_predict(xy)
    dist = ((xy - km.cluster_centers_[labels]) ** 2).sum(axis=1)
    order = np.lexsort((dist, labels))  # by cluster, then distance to the centre
    first = np.ones(order.size, bool)
    first[1:] = labels[order][1:] != labels[order][:-1]
    return _scatter(dense, cand[order[first]])


def uniform_sample(dense: np.ndarray, rng: np.random.Generator, fraction: float) -> np.ndarray:
    """round(fraction·#valid) valid pixels drawn uniformly without replacement."""
    dense = _check_dense(dense)
    valid = _valid_flat(dense)
    k = int(round(fraction * valid.size))
    return _scatter(dense, rng.choice(valid, k, replace=False) if k else valid[:0])


def lines_sample(dense: np.ndarray, rng: np.random.Generator, beams: int, step: int | None = None) -> np.ndarray:
    """Lidar-like scan lines: `beams` rows evenly spread with a random phase, every `step`-th valid pixel."""
    dense = _check_dense(dense)
    h, w = dense.shape
    beams = min(beams, h)
    spacing = h / beams
    step = max(1, int(round(LIDAR_STEP_RATIO * spacing))) if step is None else step
    rows = np.minimum((rng.uniform(0, spacing) + np.arange(beams) * spacing).astype(np.int64), h - 1)
    cols = np.arange(int(rng.integers(step)), w, step)
    mask = np.zeros((h, w), bool)
    mask[np.ix_(rows, cols)] = True
    mask &= (dense > 0) & np.isfinite(dense)
    return np.where(mask, dense, np.float32(0)).astype(np.float32)


def remove_outliers(sparse: np.ndarray, kernel: int = 7, threshold_m: float = 1.5) -> np.ndarray:
    """Validity mask of sparse points: a point is dropped when the nearest valid point in its kernel×kernel
    neighbourhood is more than `threshold_m` closer (a background point seen through a foreground edge)."""
    import cv2

    sparse = np.asarray(sparse, np.float32)
    valid = sparse > 0
    near = np.where(valid, sparse, np.float32(np.inf))
    nearest = cv2.erode(near, np.ones((kernel, kernel), np.uint8), borderType=cv2.BORDER_CONSTANT,
                        borderValue=float(np.inf))
    return valid & ~(sparse - nearest > threshold_m)


def density(sparse: np.ndarray) -> float:
    """Fraction of pixels that hold a measurement."""
    return float(np.count_nonzero(sparse)) / max(1, sparse.size)
