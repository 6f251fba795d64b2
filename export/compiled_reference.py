"""The pure-torch reference under `torch.compile`: what a user who cares about speed would try first on the same
loop, before porting anything. The protocol is `TorchBackend`'s unchanged (per inner step the null-image and the
real-image forward passes, backward through the whole network, Adam; then a forward to predict); only the two
forward functions are compiled: the loss (TorchInductor also compiles its backward through AOTAutograd) and the
prediction. Adam stays eager (9 k parameters: a few hundred microseconds).

The compiled functions read the parameters as graph inputs (inductor's default, no freezing), so Adam's in-place
updates and `reset()` reach them without recompiling. The first frame pays the compilation (measured by `bench`
and reported apart); `warm_up` runs it on one frame and restores the source state, so the timed frames see exactly
what the eager reference sees. `backend="eager"` runs dynamo's capture without inductor (the code path in seconds,
for tests)."""
from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import torch

from proxytta_edge.edge_runtime.methods import MethodSpec

from .model import EdgeDC
from .proxy import ProxyHeads
from .torch_backend import TorchBackend


class CompiledTorchBackend(TorchBackend):
    def __init__(self, model: EdgeDC, heads: ProxyHeads | None, method: MethodSpec, seed: int = 0,
                 mode: str = "adapt-then-predict", compile_mode: str | None = None, backend: str = "inductor",
                 **kw: Any):
        super().__init__(model, heads, method, seed=seed, mode=mode, **kw)
        # dynamo reports each graph break (the float() of every loss term) as a warning with a traceback
        logging.getLogger("torch._dynamo").setLevel(logging.ERROR)
        ad = self.adaptation
        opts = dict(mode=compile_mode, dynamic=False, backend=backend)
        # `loss` ends in float() of each term: dynamo breaks the graph there, so the compiled region is everything
        # that makes tensors (encode ×2, decode, proxy heads, losses) and its backward
        ad.loss = torch.compile(ad.loss, **opts)
        net = torch.compile(ad.model, **opts)

        def predict(rgb: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
            with torch.no_grad():
                return net(rgb, sparse)

        ad.predict = predict
        self.compile_s: float | None = None

    def warm_up(self, rgb: np.ndarray, sparse: np.ndarray) -> float:
        """Compile on one frame (every graph the timed frames run: loss forward and backward, predict), then
        restore the source weights and a fresh optimiser. Returns the seconds it took."""
        t = time.perf_counter()
        self.process(rgb, sparse, 0)
        self.compile_s = time.perf_counter() - t
        self.reset()
        self.stats = type(self.stats)()
        return self.compile_s
