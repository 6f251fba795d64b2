"""An accuracy monitor from the sensor itself: ground truth never exists on a device, sparse measurements do.

On probe frames (every `every` frames) a fraction of the sparse points is held out: removed from the network's
input, so from the loss too (the loss constants are computed from that input), and used only to score the adapted
prediction against the source one (the source weights on the same input: one extra predict pass, on probe frames
only). When the adapted error exceeds the source error by more than `margin` over the last `window` probes, the
engine resets to the source weights and pauses adaptation for `pause_frames` frames (doubled each time it acts
again without a good window in between): adaptation can then be worse than none only between two probes.

A setting harmful once is likely harmful again, and one that ruins the weights within a frame would do it again
between two probes: so each action also scales the learning rate down (`backoff`, the engine builds the resumed
optimiser with `lr_scale`), and the first `probation` frames after a pause are each probed and judged alone, so
that a resumed adaptation that is still worse is stopped at its first frame, not a window later."""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass
class MonitorConfig:
    every: int = 5  # a probe frame every N frames (0: off)
    holdout: float = 0.2  # share of the frame's sparse points held out on a probe frame
    window: int = 2  # probes compared
    margin: float = 0.02  # act when adapted > (1 + margin) × source over the window
    pause_frames: int = 30  # adaptation pauses this long after acting (doubling while it keeps acting)
    min_points: int = 10  # held-out points a probe needs to count
    first: int = 9  # no probe before this frame (adaptation has barely started; short streams stay unprobed)
    probation: int = 4  # after a pause, this many frames are each probed and judged alone
    backoff: float = 0.5  # each action multiplies the learning rate the adaptation resumes with by this
    seed: int = 0

    @property
    def enabled(self) -> bool:
        return self.every > 0 and 0 < self.holdout < 1


class AccuracyMonitor:
    def __init__(self, config: MonitorConfig | None = None):
        self.config = config or MonitorConfig()
        self.rng = np.random.default_rng(self.config.seed)
        self.probes: deque[tuple[float, float, int]] = deque(maxlen=self.config.window)
        self.paused_until = -1
        self.pause = self.config.pause_frames
        self.lr_scale = 1.0  # of the method's lr, after the actions so far

    def on_probation(self, index: int) -> bool:
        return 0 <= self.paused_until <= index < self.paused_until + self.config.probation

    def is_probe(self, index: int) -> bool:
        c = self.config
        return c.enabled and ((index >= c.first and index % c.every == c.every - 1) or self.on_probation(index))

    def paused(self, index: int) -> bool:
        return index < self.paused_until

    def split(self, sparse: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the input with the held-out points removed, the held-out mask)."""
        idx = np.flatnonzero(sparse > 0)
        held = np.zeros(sparse.shape, bool)
        n = int(round(self.config.holdout * idx.size))
        if n:
            held.flat[self.rng.choice(idx, n, replace=False)] = True
        return np.where(held, np.float32(0), sparse).astype(np.float32, copy=False), held

    @staticmethod
    def error_mm(depth: np.ndarray, sparse: np.ndarray, held: np.ndarray) -> float:
        return float(np.abs(depth[held] - sparse[held]).mean() * 1000.0) if held.any() else float("nan")

    def record(self, adapted_mm: float, source_mm: float, points: int, index: int) -> str | None:
        """Add a probe; returns why adaptation must stop (reset and pause), or None."""
        c = self.config
        if points < c.min_points or not (np.isfinite(adapted_mm) and np.isfinite(source_mm)):
            return None
        self.probes.append((adapted_mm, source_mm, points))
        probation = self.on_probation(index)
        need = 1 if probation else c.window  # a probation probe is judged alone
        if len(self.probes) < need:
            return None
        window = list(self.probes)[-need:]
        w = np.array([p[2] for p in window], float)
        adapted = float(np.average([p[0] for p in window], weights=w))
        source = float(np.average([p[1] for p in window], weights=w))
        if adapted <= (1 + c.margin) * source:
            self.pause = c.pause_frames  # a good window: the next pause starts short again
            return None
        self.probes.clear()
        self.paused_until = index + 1 + self.pause
        self.lr_scale *= c.backoff
        over = "on a probation frame" if probation else f"over {c.window} probes"
        why = (f"held-out error adapted {adapted:.1f} mm > source {source:.1f} mm {over}; adaptation paused for "
               f"{self.pause} frames, then resumes at {self.lr_scale:g}× the learning rate")
        self.pause *= 2
        return why

    def reset(self) -> None:
        self.probes.clear()
