"""Proxy embeddings for the replay report's figure (the paper's Supp. F): the per-pixel vectors the proxy loss
compares, on the report's panel frame, before adaptation (source layer) and after it (the layer a method ended
the stream with).

- (I, z): q = g'(e(I, z)), the target projector on the real image, the vector ℓproxy moves;
- (I0, z): p = h(g(e(I0, z))), the null-image branch, the target it is pulled towards.

They come from the torch model (the bundle's graphs expose p only, and the adapt step keeps q inside), so this
lives beside the torch model in `export`; edge_runtime/report.py only plots the arrays. The model folder must be
the bundle's source: its adaptation layer is compared with the bundle's before anything is drawn."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

SAMPLE_PIXELS = 300  # per set; four sets of this size keep t-SNE at a few seconds on two cores
PREFERENCE = ("proxytta-fast", "proxytta", "lz-lsm", "lz", "bn-adapt-loss")


def _pick(weights: dict[str, dict], source: dict[str, np.ndarray]) -> str | None:
    """The method whose adapted layer the figure shows: the first of PREFERENCE that ran and moved its layer."""
    def moved(name: str) -> bool:
        return any(not np.array_equal(weights[name][k].numpy(), source[k]) for k in source if k in weights[name])

    ordered = [n for n in PREFERENCE if n in weights] + [n for n in weights if n not in PREFERENCE]
    return next((n for n in ordered if moved(n)), None)


def panel_embeddings(panel: dict[str, Any], bundle: Any, model_dir: str | Path,
                     sample: int = SAMPLE_PIXELS, seed: int = 0) -> dict[str, Any]:
    """{"method", "frame", "sets": {label: sample×D array}, "cos_before", "cos_after"}, or {"skipped": why}."""
    if not panel.get("weights"):
        return {"skipped": "no method reported its adapted weights (the figure needs the onnx backend)"}
    source = {k: v for k, v in bundle.adapter_state().items() if k.startswith("adapter.")}
    name = _pick(panel["weights"], source)
    if name is None:
        return {"skipped": "no method changed the adaptation layer on this stream"}
    import torch

    from .model import load_model, to_tensors

    try:
        model, heads = load_model(model_dir)
    except Exception as exc:  # a missing or foreign model folder only costs the figure, never the replay
        return {"skipped": f"model folder {model_dir} could not be loaded ({type(exc).__name__}: {exc})"}
    mine = {f"adapter.{k}": v.detach().numpy() for k, v in model.adapter.state_dict().items()}
    if heads is None or mine.keys() != source.keys() or \
            any(mine[k].shape != source[k].shape or not np.allclose(mine[k], source[k], atol=1e-6) for k in source):
        return {"skipped": f"{model_dir} is not the source model of {bundle.path} (its adaptation layer differs)"}
    model.eval()
    heads.eval()
    adapted = {k[len("adapter."):]: v for k, v in panel["weights"][name].items() if k.startswith("adapter.")}
    rgb, sparse = to_tensors(panel["rgb"], panel["sparse"])
    out: dict[str, Any] = {"method": name, "frame": panel["frame"], "sets": {}}
    with torch.no_grad():
        feats = model.encode(rgb, sparse)
        null = model.encode(model.null_image(rgb), sparse)
        vectors = {}
        for when, state in (("before", None), ("adapted", adapted)):
            if state is not None:
                model.adapter.load_state_dict(state)
            q = heads.target(model.proxy_feature(model.adapt(feats.image), feats))
            p = heads.online(model.proxy_feature(model.adapt(null.image), null))
            vectors[when] = (q.numpy(), p.numpy())
            cos = torch.nn.functional.cosine_similarity(q, p, dim=1).mean()
            out[f"cos_{'before' if state is None else 'after'}"] = float(cos)
    n = vectors["before"][0].shape[0]
    idx = np.random.default_rng(seed).choice(n, size=min(sample, n), replace=False)
    out["sets"] = {"(I,z) before": vectors["before"][0][idx], "(I0,z) before": vectors["before"][1][idx],
                   "(I,z) adapted": vectors["adapted"][0][idx], "(I0,z) adapted": vectors["adapted"][1][idx]}
    out["pixels"] = int(idx.size)
    return out
