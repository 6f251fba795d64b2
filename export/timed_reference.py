"""The torch reference as `proxytta bench` times it: the pure-torch reference (eager and under `torch.compile`) a
bundle's runtime is timed against, its adapted weights named as the engine names them, and bundles exported for
other input sizes. edge_runtime/bench/runner.py drives it through these three methods and never imports `export`
itself."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from proxytta_edge.edge_runtime.methods import MethodSpec

from .archs import check_matches_bundle
from .compiled_reference import CompiledTorchBackend
from .model import load_model
from .torch_backend import TorchBackend


class TorchReferences:
    """The bundle's source model, checked against the bundle (another arch or other weights are refused)."""

    def __init__(self, model_dir: str | Path, arch: str | None, bundle: Any, compiled: bool = True,
                 compile_backend: str = "inductor"):
        self.model, self.heads = load_model(model_dir, arch)
        check_matches_bundle(self.model, bundle.manifest, str(model_dir), str(bundle.path))
        self.compiled, self.compile_backend = compiled, compile_backend

    def sides(self, spec: MethodSpec, mode: str, rgb: np.ndarray, sparse: np.ndarray
              ) -> tuple[dict[str, Any], float | None]:
        """{"reference": eager [, "compiled": torch.compile]} for one row, and the compilation's seconds (run on
        this frame, then back to the source state, so the timed frames start where the eager side does)."""
        sides: dict[str, Any] = {"reference": TorchBackend(self.model, self.heads, spec, mode=mode)}
        if not self.compiled:
            return sides, None
        comp = CompiledTorchBackend(self.model, self.heads, spec, mode=mode, backend=self.compile_backend)
        compile_s = comp.warm_up(rgb, sparse)
        sides["compiled"] = comp
        return sides, compile_s

    @staticmethod
    def weights(backend: TorchBackend) -> dict[str, torch.Tensor]:
        """The reference's adaptation layer and decoder BatchNorm tensors under the engine's names
        (`adapter.*`, `bn.PATH.weight|bias|running_mean|running_var`), as `Engine.weights_state` gives them."""
        m = backend.adaptation.model
        out = {f"adapter.{k}": v.detach() for k, v in m.adapter.state_dict().items()}
        for path, bn in m.decoder_batchnorms().items():
            for attr in ("weight", "bias", "running_mean", "running_var"):
                out[f"bn.{path}.{attr}"] = getattr(bn, attr).detach()
        return out

    def export_for_size(self, height: int, width: int, out: Path, parity_uri: str) -> Path:
        """A fast-variant bundle of the same model for another input size; returns where it was written (beside
        `out` when it failed its checks, see bundle_writer.export_bundle)."""
        from .bundle_writer import export_bundle

        return export_bundle(self.model, self.heads, height, width, out, variants=("fast",), parity_uri=parity_uri,
                             progress=False).path
