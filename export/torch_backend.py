"""The pure-torch reference as a replay/bench backend, frame in → FrameResult out, like the edge engine."""
from __future__ import annotations

import time

import numpy as np

from proxytta_edge.edge_runtime.engine import EngineStats, FrameResult
from proxytta_edge.edge_runtime.guard import Event, GuardConfig
from proxytta_edge.edge_runtime.methods import MethodSpec

from .model import EdgeDC, to_tensors
from .proxy import ProxyHeads
from .reference import make_adaptation


class TorchBackend:
    """Runs the paper's protocol unchanged: per inner step a null-image and a real-image forward pass,
    backward through the whole network, Adam; then one more forward to predict. Frames with fewer sparse points
    than the guard's `min_sparse_points` are predicted without adapting (as on the edge engine)."""

    def __init__(self, model: EdgeDC, heads: ProxyHeads | None, method: MethodSpec, seed: int = 0,
                 mode: str = "adapt-then-predict", guard: GuardConfig | None = None):
        self.method = method
        self.mode = mode
        self.min_sparse_points = (guard or GuardConfig()).min_sparse_points
        self.adaptation = make_adaptation(model, heads, method, seed)
        self.stats = EngineStats()

    def reset(self) -> None:
        self.adaptation.reset()

    def process(self, rgb: np.ndarray, sparse: np.ndarray, index: int | None = None) -> FrameResult:
        t0 = time.perf_counter()
        index = self.stats.frames if index is None else index
        x, z = to_tensors(rgb, sparse)
        events = []
        adapt = self.method.adapts and int(np.count_nonzero(sparse > 0)) >= self.min_sparse_points
        if self.method.adapts and not adapt:
            self.stats.sparse_skipped += 1
            events.append(Event(index, "sparse-skip", "too few sparse points to adapt on"))
            self.stats.events.append(events[-1])
        depth, log = self.adaptation.process(x, z, adapt=adapt, low_latency=self.mode == "low-latency")
        total_ms = (time.perf_counter() - t0) * 1000
        self.stats.frames += 1
        self.stats.steps += len(log)
        return FrameResult(depth[0, 0].numpy(), log[-1] if log else {}, {"total": total_ms}, len(log), events)
