"""What several tools share: the frame a graph is measured on, and onnxruntime's optimisation levels by name."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from proxytta_edge.adapters import open_source
from proxytta_edge.edge_runtime.bench.worker import random_frame

# --opt-level names → onnxruntime.GraphOptimizationLevel members
OPT_LEVELS = {"disable": "ORT_DISABLE_ALL", "basic": "ORT_ENABLE_BASIC", "extended": "ORT_ENABLE_EXTENDED",
              "all": "ORT_ENABLE_ALL"}
REAL_DESK = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "tum_fr1_desk"


def frame_for(uri: str | None, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """(rgb, sparse) of the first frame of `uri` at h×w; without a URI the first TUM fr1/desk frame beside the
    checkout (../shared/data/real), else a fixed random frame."""
    if uri is None:
        if not REAL_DESK.is_dir():
            return random_frame(h, w)
        uri = f"tum:{REAL_DESK}"
    with open_source(uri, size=f"{h}x{w}") as src:
        f = src[0]
    return f.rgb, f.sparse
