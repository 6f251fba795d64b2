"""Keeping adaptation safe online: drop non-finite steps, skip frames with (almost) no sparse points, undo a frame's
steps when the weights it delivers fit the frame worse than the weights it started from (a learning rate that ruins
the weights in one step: no history needed, so it works from the first frame and at one inner step), and when the loss runs far above its recent level or the prediction collapses,
roll back to the last good snapshot (taken while the loss was stable), resetting to the source weights only when
that fails too."""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class GuardConfig:
    window: int = 30  # frames of loss history
    warmup: int = 5  # frames before the loss test may fire
    loss_factor: float = 4.0  # fire when the frame's loss exceeds factor × the recent median
    frame_loss_factor: float = 2.0  # undo a frame's steps when the updated weights fit this × worse than its start
    collapse_std_m: float = 1e-3  # fire when the predicted depth is (almost) constant
    collapse_bound_frac: float = 0.95  # ... or when this share of pixels sits on the output bounds
    enabled: bool = True
    # a frame with fewer sparse points is predicted, never adapted on (an unpaired lidar frame, a stereo dropout):
    # ℓz on a handful of points pulls the whole map to them
    min_sparse_points: int = 20
    snapshot_every: int = 10  # consecutive stable frames between last-good snapshots
    stable_factor: float = 1.5  # a frame's loss is stable at most this × the recent median


@dataclass
class Event:
    frame: int
    kind: str  # "nan-step", "frame-undone", "divergence", "collapse", "reset", "sparse-skip", "budget-skip",
    #            "budget-short", "monitor-pause", "monitor-reset", "state-load-failed"
    detail: str

    def to_dict(self) -> dict:
        return {"frame": self.frame, "kind": self.kind, "detail": self.detail}


@dataclass
class DivergenceGuard:
    config: GuardConfig = field(default_factory=GuardConfig)

    def __post_init__(self) -> None:
        self.history: deque[float] = deque(maxlen=self.config.window)
        self.stable_run = 0
        self.last_good: Any = None  # an opaque snapshot the engine takes and restores
        self.last_good_tried = False  # rolled back to it once already, and failed again before a newer one

    def clear(self) -> None:
        """Forget the loss history and the last good snapshot (after a reset to the source)."""
        self.history.clear()
        self.stable_run = 0
        self.last_good, self.last_good_tried = None, False

    def snapshot(self) -> dict[str, Any]:
        """The guard's state, for the engine's per-frame snapshot (the last good snapshot by reference)."""
        return {"history": list(self.history), "stable_run": self.stable_run, "last_good": self.last_good,
                "last_good_tried": self.last_good_tried}

    def restore(self, snap: dict[str, Any]) -> None:
        self.history.clear()
        self.history.extend(snap["history"])
        self.stable_run, self.last_good, self.last_good_tried = (snap["stable_run"], snap["last_good"],
                                                                 snap["last_good_tried"])

    def check_loss(self, loss: float) -> str | None:
        """None when fine, else why it fired. A firing loss is not added to the history."""
        c = self.config
        if not c.enabled or not np.isfinite(loss):
            return None
        if len(self.history) >= c.warmup:
            level = float(np.median(self.history))
            if level > 0 and loss > c.loss_factor * level:
                self.stable_run = 0
                return f"loss {loss:.4g} > {c.loss_factor:g} × recent median {level:.4g}"
        stable = len(self.history) >= c.warmup and loss <= c.stable_factor * float(np.median(self.history))
        self.stable_run = self.stable_run + 1 if stable else 0
        self.history.append(loss)
        return None

    def check_delivered(self, before: float | None, after: float | None) -> str | None:
        """Why the frame's steps must be undone, or None: the fit of what the updated weights predict (`after`,
        fit_loss of the delivered depth) exceeds `frame_loss_factor` × the fit of the weights the frame started
        from (`before`), or is non-finite. Judged on the delivered prediction, so it works at one inner step."""
        c = self.config
        if not c.enabled or before is None or after is None or not np.isfinite(before):
            return None
        if not np.isfinite(after):
            return f"the updated weights predict non-finite depth (the frame's start fitted at {before:.4g})"
        if before > 0 and after > c.frame_loss_factor * before:
            return (f"the updated weights fit worse: {after:.4g} > {c.frame_loss_factor:g} × the frame's start "
                    f"{before:.4g}")
        return None

    def snapshot_due(self) -> bool:
        """True once every `snapshot_every` consecutive stable frames (the engine then takes a snapshot)."""
        if self.config.enabled and self.stable_run >= self.config.snapshot_every:
            self.stable_run = 0
            return True
        return False

    def keep(self, snapshot: Any) -> None:
        self.last_good, self.last_good_tried = snapshot, False

    def fallback(self) -> Any:
        """The snapshot to roll back to, or None: reset to source (none kept, or it failed once already)."""
        if self.last_good is None or self.last_good_tried:
            return None
        self.last_good_tried = True
        self.stable_run = 0
        return self.last_good

    def check_prediction(self, depth: np.ndarray, min_depth: float, max_depth: float) -> str | None:
        c = self.config
        if not c.enabled:
            return None
        if not np.isfinite(depth).all():
            return "prediction has NaN or inf"
        std = float(depth.std())
        if std < c.collapse_std_m:
            return f"prediction collapsed to a constant (std {std:.2e} m)"
        span = max_depth - min_depth
        at_bounds = float(((depth <= min_depth + 1e-3 * span) | (depth >= max_depth - 1e-3 * span)).mean())
        if at_bounds > c.collapse_bound_frac:
            return f"prediction collapsed onto the output bounds ({at_bounds:.0%} of pixels)"
        return None


def fit_loss(depth: np.ndarray, z: np.ndarray, z_valid: np.ndarray, edge_wx: np.ndarray, edge_wy: np.ndarray,
             w_z: float, w_sm: float) -> float:
    """w_z·ℓz + w_sm·ℓsm of a prediction (export/losses.py's definitions in numpy, from the frame's loss
    constants): what the undo compares, computed from passes the frame runs anyway."""
    d = np.asarray(depth, np.float64)
    v = np.asarray(z_valid, np.float64)
    lz = float((v * np.abs(d - z)).sum() / max(float(v.sum()), 1.0))
    lsm = float((edge_wx * np.abs(np.diff(d, axis=-1))).mean() + (edge_wy * np.abs(np.diff(d, axis=-2))).mean())
    return float(w_z) * lz + float(w_sm) * lsm
