"""An accuracy monitor from the sensor itself: ground truth never exists on a device, sparse measurements do.

What it scores is what adaptation carried into a probe frame: the frame's first forward pass (computed before
its inner steps, so by weights that have never seen this frame) against the source weights on the same input,
at held-out sparse points. The held-out points are whole spatial tiles (`tile_px` squares, a `holdout` share of
the tiles that have at least `min_points` points): removed from the network's input, so from the loss too, and
no held-out point has a measured neighbour inside its tile for either prediction to copy.

The decision is a paired test on magnitudes over tiles: per held-out tile, the mean absolute error (mm) of the
adapted and of the source prediction; pooled over the last `window` probes, a one-sided paired test of "adapted
is worse" on the log ratio of the two (the sign-flip randomisation test of the mean of log e_adapted − log
e_source, `log_ratio_worse`: it weighs magnitudes, so a minority of ruined tiles counts and a majority of
negligibly worse ones does not, and the log keeps far tiles from drowning near ones). Two levels of evidence, two
actions:

- adapted worse than source (p < `level`): **pause**. Adaptation stops for
  `pause_frames` frames (doubling while it keeps acting, at most `max_pause_frames`) and those frames are
  predicted with the source weights; the adapted weights are kept, and the first `probation` frames after the
  pause are each probed (judged alone) with them, so the adaptation carries on when the evidence turns.
- adapted worse than (1 + `margin`) × source (p < `level` on log e_adapted − log((1 + margin)·e_source)): **reset**
  to the source weights, and pause.

Each action scales the learning rate the adaptation resumes with by `backoff` (not below `min_lr_scale`);
after `recover_after` good windows in a row (p ≥ level) the pause halves (not below `pause_frames`) and the
scale is divided by `backoff` (not above 1). No probe runs while adaptation is paused. `act=False` probes and
judges but never acts (to measure the test against ground truth)."""
from __future__ import annotations

import copy
from collections import deque
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

PAUSE, RESET = "pause", "reset"


@dataclass
class MonitorConfig:
    every: int = 5  # a probe frame every N frames (0: off)
    holdout: float = 0.2  # share of the frame's eligible tiles held out on a probe frame
    tile_px: int = 40  # side of a held-out tile in pixels (the input is cut into a grid of them)
    min_points: int = 3  # sparse points a tile needs to be eligible (and counted)
    min_tiles: int = 6  # held-out tiles a window needs before it is judged
    window: int = 2  # probes whose tiles are pooled into one test
    level: float = 0.01  # act when the test's one-sided p-value is below this
    margin: float = 0.05  # reset only when adapted is worse than (1 + margin) × source; otherwise pause
    pause_frames: int = 30  # adaptation pauses this long after acting (doubling while it keeps acting)
    max_pause_frames: int = 240  # the pause never grows beyond this
    first: int = 4  # no probe before this frame (adaptation has barely started; short streams stay unprobed)
    probation: int = 4  # after a pause, this many frames are each probed and judged alone
    backoff: float = 0.5  # each action multiplies the learning rate the adaptation resumes with by this
    min_lr_scale: float = 0.125  # the learning-rate scale never goes below this
    recover_after: int = 3  # good windows in a row after which pause and learning-rate scale step back
    act: bool = True  # False: probe and judge, never act
    seed: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            problem = _problem(f.name, getattr(self, f.name), self)
            if problem:
                from proxytta_edge.adapters.errors import KitError

                raise KitError(f"monitor setting {f.name} = {getattr(self, f.name)!r}: expected {problem}")

    @property
    def enabled(self) -> bool:
        return self.every > 0


# (lowest, highest, lowest inclusive, highest inclusive) of every numeric setting; None: unbounded
RANGES: dict[str, tuple[float | None, float | None, bool, bool]] = {
    "every": (0, None, True, True), "holdout": (0, 1, False, False), "tile_px": (2, None, True, True),
    "min_points": (1, None, True, True), "min_tiles": (1, None, True, True), "window": (1, None, True, True),
    "level": (0, 1, False, False), "margin": (0, None, True, True), "pause_frames": (1, None, True, True),
    "max_pause_frames": (1, None, True, True), "first": (0, None, True, True), "probation": (0, None, True, True),
    "backoff": (0, 1, False, True), "min_lr_scale": (0, 1, False, True), "recover_after": (1, None, True, True),
    "seed": (0, None, True, True),
}


def _problem(name: str, value: Any, config: MonitorConfig) -> str | None:
    """Why `value` does not fit setting `name`, or None."""
    want = {f.name: f.type for f in fields(MonitorConfig)}[name]
    if want == "bool":
        return None if isinstance(value, bool) else "true or false"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (want == "int" and not isinstance(value, int)):
        return "an integer" if want == "int" else "a number"
    if not np.isfinite(value):
        return "a finite number"
    lo, hi, lo_in, hi_in = RANGES[name]
    low = lo is not None and (value < lo or (value == lo and not lo_in))
    high = hi is not None and (value > hi or (value == hi and not hi_in))
    if low or high:
        return " and ".join(([f"{'≥' if lo_in else '>'} {lo:g}"] if lo is not None else []) +
                            ([f"{'≤' if hi_in else '<'} {hi:g}"] if hi is not None else []))
    if name == "max_pause_frames" and value < config.pause_frames:
        return f"≥ pause_frames ({config.pause_frames})"
    return None


FLIPS = 4096  # random sign patterns of the randomisation test beyond EXACT_UP_TO pairs
EXACT_UP_TO = 12  # pairs up to which every sign pattern is enumerated


def mean_difference_worse(err_adapted: np.ndarray, err_source: np.ndarray, margin: float = 0.0
                          ) -> tuple[float, float]:
    """(one-sided p-value of "adapted is worse on the mean", share of untied pairs where it is) for paired errors:
    the sign-flip randomisation test of the mean of d = adapted − (1 + margin)·source (under "no difference" each
    d is as likely −d): every sign pattern up to EXACT_UP_TO pairs, else FLIPS seeded random ones. A mean test,
    because the error the user sees is a mean: a few ruined tiles count by how much they are ruined."""
    d = np.asarray(err_adapted, float) - (1.0 + margin) * np.asarray(err_source, float)
    d = d[d != 0]
    n = d.size
    if n == 0:
        return 1.0, float("nan")
    observed = float(d.sum())
    if n <= EXACT_UP_TO:
        signs = 1 - 2 * ((np.arange(2 ** n)[:, None] >> np.arange(n)[None, :]) & 1)
        p = float(np.mean(signs @ d >= observed - 1e-9 * np.abs(d).sum()))
    else:
        signs = np.random.default_rng(n).choice((-1.0, 1.0), (FLIPS, n))
        p = float((1 + np.count_nonzero(signs @ d >= observed - 1e-9 * np.abs(d).sum())) / (FLIPS + 1))
    return p, float(np.mean(d > 0))


def log_ratio_worse(err_adapted: np.ndarray, err_source: np.ndarray, margin: float = 0.0) -> tuple[float, float]:
    """mean_difference_worse on log errors: d = log(e_adapted) − log((1 + margin)·e_source) per tile, so a far tile's
    millimetres do not drown a near one's and the margin is a ratio."""
    ea, es = np.asarray(err_adapted, float), np.asarray(err_source, float)
    return mean_difference_worse(np.log(ea + LOG_FLOOR_MM), np.log((1.0 + margin) * (es + LOG_FLOOR_MM)))


LOG_FLOOR_MM = 1e-3  # keeps a tile predicted exactly finite in the log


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
        """A probe frame: on the schedule or on probation, never while adaptation is paused."""
        c = self.config
        if not c.enabled or self.paused(index):
            return False
        return (index >= c.first and index % c.every == c.every - 1) or self.on_probation(index)

    def paused(self, index: int) -> bool:
        return index < self.paused_until

    def split(self, sparse: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the input with the held-out tiles' points removed, per pixel the held-out tile's number or −1).
        No tile is held out when fewer than two are eligible."""
        c = self.config
        h, w = sparse.shape[-2:]
        rows, cols = -(-h // c.tile_px), -(-w // c.tile_px)
        valid = sparse.reshape(h, w) > 0
        tile_of = (np.arange(h)[:, None] // c.tile_px) * cols + np.arange(w)[None, :] // c.tile_px
        per_tile = np.bincount(tile_of[valid], minlength=rows * cols)
        eligible = np.flatnonzero(per_tile >= c.min_points)
        labels = np.full((h, w), -1, np.int32)
        n = int(round(c.holdout * eligible.size))
        if eligible.size >= 2 and n >= 1:
            chosen = self.rng.choice(eligible, min(n, eligible.size - 1), replace=False)
            held = valid & np.isin(tile_of, chosen)
            labels[held] = tile_of[held]
        labels = labels.reshape(sparse.shape)
        return np.where(labels >= 0, np.float32(0), sparse).astype(np.float32, copy=False), labels

    def score(self, adapted: np.ndarray, source: np.ndarray, sparse: np.ndarray, labels: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """Per held-out tile, the mean absolute error (mm) of the adapted and of the source prediction."""
        held = labels.reshape(adapted.shape) >= 0
        tile = labels.reshape(adapted.shape)[held]
        z = sparse.reshape(adapted.shape)[held]
        ids, inv = np.unique(tile, return_inverse=True)
        n = np.bincount(inv).astype(float)
        ea = np.bincount(inv, np.abs(adapted[held] - z)) / n * 1000.0
        es = np.bincount(inv, np.abs(source[held] - z)) / n * 1000.0
        return ea, es

    def record(self, err_adapted: np.ndarray, err_source: np.ndarray, index: int) -> dict[str, Any]:
        """Add a probe's per-tile errors and judge. Returns `heldout_p` (p of "adapted is worse"),
        `heldout_p_margin` (p of "worse by the margin"), `heldout_worse_share` (share of tiles adapted is worse
        on), NaN when not judged; `act`: PAUSE, RESET or None; `why`: the reason of an action."""
        c = self.config
        nan = float("nan")
        out: dict[str, Any] = {"heldout_p": nan, "heldout_p_margin": nan, "heldout_worse_share": nan, "act": None,
                               "why": None}
        if err_adapted.size == 0:
            return out
        if not np.isfinite(err_adapted).all():  # a non-finite adapted prediction: worse, no test needed
            if c.act:
                out.update(act=RESET, why=self._act(index, "the adapted prediction is non-finite on held-out tiles"))
            return out
        self.probes.append((np.asarray(err_adapted, float), np.asarray(err_source, float)))
        probation = self.on_probation(index)
        window = list(self.probes)[-1:] if probation else list(self.probes)  # a probation probe is judged alone
        ea, es = np.concatenate([w[0] for w in window]), np.concatenate([w[1] for w in window])
        if ea.size < (1 if probation else c.min_tiles) or (not probation and len(window) < c.window):
            return out
        p, share = log_ratio_worse(ea, es)
        p_margin = log_ratio_worse(ea, es, c.margin)[0]
        out.update(heldout_p=p, heldout_p_margin=p_margin, heldout_worse_share=share)
        if p >= c.level:
            self._good_window()
            return out
        if c.act:
            kind = RESET if p_margin < c.level else PAUSE
            over = "on a probation frame" if probation else f"over {len(window)} probes"
            out.update(act=kind, why=self._act(index, (
                f"held-out error adapted {ea.mean():.1f} mm vs source {es.mean():.1f} mm {over}, worse on "
                f"{share:.0%} of {ea.size} tiles (sign-flip test of the log ratio p {p:.2g}, by more than {c.margin:.0%}: "
                f"p {p_margin:.2g}; level {c.level:g})")))
        return out

    def _good_window(self) -> None:
        self.good_run += 1
        if self.good_run >= self.config.recover_after:
            self.good_run = 0
            self.pause = max(self.config.pause_frames, self.pause // 2)
            self.lr_scale = min(1.0, self.lr_scale / self.config.backoff)

    def _act(self, index: int, why: str) -> str:
        c = self.config
        self.probes.clear()
        self.good_run = 0
        self.paused_until = index + 1 + self.pause
        self.lr_scale = max(c.min_lr_scale, self.lr_scale * c.backoff)
        why = f"{why}; adaptation paused for {self.pause} frames, then resumes at {self.lr_scale:g}× the learning rate"
        self.pause = min(c.max_pause_frames, self.pause * 2)
        return why

    def forget_window(self) -> None:
        """Drop the pooled probes (the weights they scored are gone); pause and back-off stay."""
        self.probes.clear()

    # -- the frame's snapshot (engine.py) and a state file (statefile.py) carry the monitor -------------
    def snapshot(self) -> dict[str, Any]:
        return {"paused_until": self.paused_until, "pause": self.pause, "lr_scale": self.lr_scale,
                "good_run": self.good_run, "rng": copy.deepcopy(self.rng.bit_generator.state),
                "probes": list(self.probes)}

    def restore(self, snap: dict[str, Any]) -> None:
        self.paused_until, self.pause, self.lr_scale, self.good_run = (snap["paused_until"], snap["pause"],
                                                                        snap["lr_scale"], snap["good_run"])
        self.rng.bit_generator.state = copy.deepcopy(snap["rng"])
        self.probes.clear()
        self.probes.extend(snap["probes"])

    def state(self) -> dict[str, Any]:
        snap = self.snapshot()
        return {**snap, "config": asdict(self.config), "probes": [[a.tolist(), s.tolist()] for a, s in self.probes]}

    def load(self, st: dict[str, Any]) -> None:
        """Restore from `state()`; raises (KeyError, ValueError, TypeError) on a malformed one, changing nothing."""
        snap = {"paused_until": int(st["paused_until"]), "pause": int(st["pause"]), "lr_scale": float(st["lr_scale"]),
                "good_run": int(st["good_run"]), "rng": dict(st["rng"]),
                "probes": [(np.asarray(a, float), np.asarray(s, float)) for a, s in st["probes"]]}
        np.random.default_rng().bit_generator.state = snap["rng"]  # refuses a malformed sampler state first
        self.restore(snap)
