"""Completion baselines that need no learning, to show what the network adds over its sparse input."""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .engine import FrameResult


def nearest_fill(sparse: np.ndarray) -> np.ndarray:
    """Each pixel takes the depth of its nearest sparse measurement (Euclidean, via OpenCV's labelled
    distance transform)."""
    import cv2

    valid = sparse > 0
    if not valid.any():
        return np.zeros_like(sparse)
    _, labels = cv2.distanceTransformWithLabels((~valid).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    # labels number the zero pixels (the measurements) in raster order
    values = np.zeros(labels.max() + 1, np.float32)
    values[labels[valid]] = sparse[valid]
    return values[labels]


def linear_fill(sparse: np.ndarray) -> np.ndarray:
    """Delaunay-linear interpolation of the sparse points, nearest outside their convex hull."""
    from scipy.interpolate import LinearNDInterpolator

    v, u = np.nonzero(sparse > 0)
    if v.size < 3:
        return nearest_fill(sparse)
    interp = LinearNDInterpolator(np.stack([v, u], 1), sparse[v, u])
    gv, gu = np.mgrid[0 : sparse.shape[0], 0 : sparse.shape[1]]
    out = interp(gv, gu).astype(np.float32)
    hole = ~np.isfinite(out)
    out[hole] = nearest_fill(sparse)[hole]
    return out


BASELINES = {"nearest": nearest_fill, "linear": linear_fill}


@dataclass(frozen=True)
class BaselineMethod:
    """A replay row that is a fill of the sparse input, not the network: what learning adds is read against it."""

    name: str
    adapts: bool = False
    description: str = ""


BASELINE_METHODS = {
    "nearest": BaselineMethod("nearest", description="nearest-neighbour fill of the sparse input (no network)"),
    "linear": BaselineMethod("linear", description="Delaunay-linear fill of the sparse input (no network)"),
}


class BaselineBackend:
    """The replay backend of a baseline: `process` fills the frame's sparse input; rgb is not used."""

    def __init__(self, name: str):
        self.fill = BASELINES[name]

    def process(self, rgb: np.ndarray, sparse: np.ndarray, index: int | None = None) -> "FrameResult":
        from .engine import FrameResult  # lazily: the model card imports this module without the engine

        t0 = time.perf_counter()
        depth = self.fill(np.asarray(sparse, np.float32))
        ms = (time.perf_counter() - t0) * 1000.0
        return FrameResult(depth, {}, {"fill": ms, "total": ms}, 0)
