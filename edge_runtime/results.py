"""What the engine returns per frame (FrameResult), keeps per run (EngineStats) and passes between its stages
per frame (Frame); shared with the torch reference backend (export/torch_backend.py)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch

from .guard import Event


@dataclass
class FrameResult:
    depth: np.ndarray  # H×W metres
    losses: dict[str, float]  # of the last inner step
    timings_ms: dict[str, float]  # per stage, and "total"
    steps: int  # inner steps actually applied
    events: list[Event] = field(default_factory=list)
    # probe frames only: heldout_err_adapted_mm, heldout_err_source_mm (mean over the held-out tiles of what the
    # weights carried in and the source predict), heldout_points, heldout_tiles, heldout_p, heldout_p_margin,
    # heldout_worse_share (NaN when not judged), monitor_action (0 none, 1 pause, 2 reset; monitor.py)
    monitor: dict[str, float] | None = None
    skipped: str | None = None  # why the frame was not adapted on: "paused", "sparse-skip" (None: it was)
    lr_scale: float = 1.0  # the monitor's learning-rate scale after the frame


class Frame(NamedTuple):
    """What encode gives once a frame: the image feature (torch view), the decoder features, the loss constants."""
    image_feature: torch.Tensor
    feats: dict[str, np.ndarray]
    constants: dict[str, np.ndarray]


@dataclass
class EngineStats:
    frames: int = 0
    steps: int = 0
    nan_steps: int = 0
    budget_skipped: int = 0
    budget_shortened: int = 0
    restores: int = 0  # the guard's recoveries from a divergence or collapse: rollbacks + guard_resets
    rollbacks: int = 0  # the guard rolled back to the last good snapshot
    guard_resets: int = 0  # the guard reset to the source (no good snapshot, or it failed too)
    sparse_skipped: int = 0
    frames_adapted: int = 0  # frames whose steps were kept
    frames_undone: int = 0  # frames whose steps were undone: the weights they delivered fitted worse
    snapshots: int = 0
    monitor_probes: int = 0
    monitor_actions: int = 0  # monitor_pauses + monitor_resets
    monitor_pauses: int = 0  # the monitor paused adaptation, keeping the adapted weights
    monitor_resets: int = 0  # the monitor reset to the source weights (and paused)
    paused_frames: int = 0
    lr_scale: float = 1.0  # the monitor's learning-rate scale at the last frame
    events: list[Event] = field(default_factory=list)

    COUNTERS = ("frames", "steps", "nan_steps", "budget_skipped", "budget_shortened", "restores", "rollbacks",
                "guard_resets", "sparse_skipped", "frames_adapted", "frames_undone", "snapshots", "monitor_probes",
                "monitor_actions", "monitor_pauses", "monitor_resets", "paused_frames")

    def to_dict(self) -> dict[str, Any]:
        return {**{k: getattr(self, k) for k in self.COUNTERS}, "lr_scale": self.lr_scale,
                "events": [e.to_dict() for e in self.events]}
