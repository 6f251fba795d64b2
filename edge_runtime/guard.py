"""Keeping adaptation safe online: drop non-finite steps, skip frames with (almost) no sparse points, undo a frame's
steps when its loss rose within the frame (a learning rate that ruins the weights in one step: no history needed,
so it works from the first frame), and when the loss runs far above its recent level or the prediction collapses,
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
    frame_loss_factor: float = 2.0  # undo a frame's steps when its last step's loss exceeds this × its first step's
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
    kind: str  # "nan-step", "frame-undone", "divergence", "collapse", "rollback", "reset", "sparse-skip", "budget-skip",
    #            "budget-short", "monitor-rollback", "monitor-resume", "state-load-failed"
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

    def reset(self) -> None:
        self.history.clear()
        self.stable_run = 0
        self.last_good, self.last_good_tried = None, False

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

    def check_frame(self, first: float | None, last: float | None) -> str | None:
        """Why the frame's steps must be undone (its loss, measured before each step, rose within the frame), or
        None. The first step's loss is that of the weights the frame started from."""
        c = self.config
        if not c.enabled or first is None or last is None or not np.isfinite(first):
            return None
        if not np.isfinite(last):  # that step was dropped, but the ones before it had already run away
            return f"loss became non-finite within the frame (its first step's {first:.4g})"
        if first > 0 and last > c.frame_loss_factor * first:
            return f"loss rose within the frame: {last:.4g} > {c.frame_loss_factor:g} × its first step's {first:.4g}"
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
