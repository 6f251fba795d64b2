"""An accuracy monitor from the sensor itself: ground truth never exists on a device, sparse measurements do.

On probe frames (every `every` frames from frame `first`) a share of the sparse points is held out: removed from
the network's input, so from the loss too (the loss constants are computed from that input), and used only to
score the adapted prediction against the source one (the source weights on the same input: one extra predict
pass, on probe frames only).

The decision is a paired test over the held-out points of the last `window` probes: per point, the adapted error
against the held-out depth minus (1 + `margin`) × the source error; a one-sided sign test of "adapted is worse"
(exact binomial tail, ties dropped) acts only when its p-value is below `level`. Acting resets to the source
weights, pauses adaptation for `pause_frames` frames (doubled while it keeps acting) and scales the learning rate
the adaptation resumes with by `backoff`; the first `probation` frames after a pause are each probed and judged
alone. After `recover_after` good windows in a row the pause length and the learning-rate scale each step back
towards their start (halved / divided by `backoff`), so one bad stretch does not cost the rest of the stream.
`act=False` probes and judges but never acts (to measure the test against ground truth)."""
from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass
class MonitorConfig:
    every: int = 5  # a probe frame every N frames (0: off)
    holdout: float = 0.2  # share of the frame's sparse points held out on a probe frame
    window: int = 2  # probes whose held-out points are pooled into one test
    level: float = 0.01  # act when the sign test's one-sided p-value is below this
    margin: float = 0.0  # a point counts as worse when adapted error > (1 + margin) × source error
    pause_frames: int = 30  # adaptation pauses this long after acting (doubling while it keeps acting)
    min_points: int = 10  # held-out points a probe needs to count
    first: int = 9  # no probe before this frame (adaptation has barely started; short streams stay unprobed)
    probation: int = 4  # after a pause, this many frames are each probed and judged alone
    backoff: float = 0.5  # each action multiplies the learning rate the adaptation resumes with by this
    recover_after: int = 3  # good windows in a row after which pause and learning-rate scale step back
    act: bool = True  # False: probe and judge, never act
    seed: int = 0

    @property
    def enabled(self) -> bool:
        return self.every > 0 and 0 < self.holdout < 1


def sign_test_worse(err_adapted: np.ndarray, err_source: np.ndarray, margin: float = 0.0) -> tuple[float, float]:
    """(one-sided p-value of "adapted is worse", share of untied points where it is) for paired per-point errors:
    the exact binomial tail P[X ≥ worse | n, ½] over the points where the two differ."""
    from scipy.special import bdtrc  # scipy.special only: scipy.stats would add tens of MB to the runtime

    d = np.asarray(err_adapted, float) - (1.0 + margin) * np.asarray(err_source, float)
    worse, better = int(np.count_nonzero(d > 0)), int(np.count_nonzero(d < 0))
    n = worse + better
    if n == 0:
        return 1.0, float("nan")
    return float(bdtrc(worse - 1, n, 0.5)) if worse else 1.0, worse / n


class AccuracyMonitor:
    def __init__(self, config: MonitorConfig | None = None):
        self.config = config or MonitorConfig()
        self.rng = np.random.default_rng(self.config.seed)
        self.probes: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.config.window)
        self.paused_until = -1
        self.pause = self.config.pause_frames
        self.lr_scale = 1.0  # of the method's lr, after the actions and recoveries so far
        self.good_run = 0  # good windows in a row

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

    def score(self, adapted: np.ndarray, source: np.ndarray, sparse: np.ndarray, held: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """Per held-out point, the absolute error (mm) of the adapted and of the source prediction."""
        z = sparse[held]
        return np.abs(adapted[held] - z) * 1000.0, np.abs(source[held] - z) * 1000.0

    def record(self, err_adapted: np.ndarray, err_source: np.ndarray, index: int) -> dict[str, Any]:
        """Add a probe's per-point errors and judge; returns the figures (`heldout_p`, `heldout_worse_share`:
        the test's p-value and the share of points adapted is worse on; NaN when not judged) and `act`: why
        adaptation must stop (reset and pause), or None."""
        c = self.config
        out: dict[str, Any] = {"heldout_p": float("nan"), "heldout_worse_share": float("nan"), "act": None}
        if err_adapted.size < c.min_points or not (np.isfinite(err_adapted).all() and np.isfinite(err_source).all()):
            if err_adapted.size >= c.min_points:  # a non-finite adapted prediction: worse, no test needed
                out["act"] = self._act(index, "the adapted prediction is non-finite on the held-out points") \
                    if c.act else None
            return out
        self.probes.append((err_adapted, err_source))
        probation = self.on_probation(index)
        need = 1 if probation else c.window  # a probation probe is judged alone
        if len(self.probes) < need:
            return out
        window = list(self.probes)[-need:]
        ea, es = np.concatenate([w[0] for w in window]), np.concatenate([w[1] for w in window])
        p, share = sign_test_worse(ea, es, c.margin)
        out.update(heldout_p=p, heldout_worse_share=share)
        if p >= c.level:
            self._good_window()
            return out
        if c.act:
            over = "on a probation frame" if probation else f"over {need} probes"
            out["act"] = self._act(index, f"held-out error adapted {ea.mean():.1f} mm vs source {es.mean():.1f} mm "
                                          f"{over}, worse on {share:.0%} of {ea.size} points (sign test p "
                                          f"{p:.2g} < {c.level:g})")
        return out

    def _good_window(self) -> None:
        self.good_run += 1
        if self.good_run >= self.config.recover_after:
            self.good_run = 0
            self.pause = max(self.config.pause_frames, self.pause // 2)
            self.lr_scale = min(1.0, self.lr_scale / self.config.backoff)

    def _act(self, index: int, why: str) -> str:
        self.probes.clear()
        self.good_run = 0
        self.paused_until = index + 1 + self.pause
        self.lr_scale *= self.config.backoff
        why = (f"{why}; adaptation paused for {self.pause} frames, then resumes at {self.lr_scale:g}× the "
               "learning rate")
        self.pause *= 2
        return why

    def forget_window(self) -> None:
        """Drop the pooled probes (the weights they scored are gone); pause and back-off stay."""
        self.probes.clear()

    # -- a state file carries the monitor (statefile.py) ------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {"config": asdict(self.config), "paused_until": self.paused_until, "pause": self.pause,
                "lr_scale": self.lr_scale, "good_run": self.good_run, "rng": self.rng.bit_generator.state,
                "probes": [[a.tolist(), s.tolist()] for a, s in self.probes]}

    def load(self, st: dict[str, Any]) -> None:
        self.paused_until, self.pause = int(st["paused_until"]), int(st["pause"])
        self.lr_scale, self.good_run = float(st["lr_scale"]), int(st["good_run"])
        self.rng.bit_generator.state = st["rng"]
        self.probes.clear()
        self.probes.extend((np.asarray(a, float), np.asarray(s, float)) for a, s in st["probes"])
