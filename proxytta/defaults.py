"""What the commands share: the shipped defaults, engine/method options, and backend factories."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BUNDLE = REPO / "bundles" / "default"
DEFAULT_MODEL = REPO / "models" / "default"
# the built-in sample: a synthetic indoor stream with fog, a domain the model was not trained on
SAMPLE_STREAM = "synthetic:indoor?shift=fog&strength=0.6&frames=30&seed=2024"


def add_engine_arguments(p: argparse.ArgumentParser, with_defaults: bool = True) -> None:
    """`with_defaults=False` leaves unset options as None, so a config file can fill them in."""
    p.add_argument("--mode", choices=("adapt-then-predict", "low-latency"),
                   default="adapt-then-predict" if with_defaults else None,
                   help="adapt-then-predict (the paper's protocol) or low-latency (use the last step's forward "
                        "pass as the prediction: no extra pass)")
    p.add_argument("--threads", type=int, default=None, help="intra-op threads for onnxruntime and torch")
    p.add_argument("--providers", default=None, help="onnxruntime execution providers, comma-separated "
                   "(default CPUExecutionProvider; e.g. CUDAExecutionProvider,CPUExecutionProvider)")
    p.add_argument("--budget-ms", type=float, default=None, help="frame deadline: skip or shorten adaptation "
                   "to hold it")
    p.add_argument("--precision", choices=("fp32", "fp16", "int8"), default="fp32" if with_defaults else None,
                   help="precision of the predict graph (fp16/int8 need a bundle exported with them)")


def add_method_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("method overrides (default: the bundle's presets)")
    g.add_argument("--lr", type=float, default=None, help="Adam learning rate")
    g.add_argument("--inner-iter", type=int, default=None, help="adaptation steps per frame")
    g.add_argument("--w-z", type=float, default=None, help="weight of the sparse-depth loss ℓz")
    g.add_argument("--w-sm", type=float, default=None, help="weight of the smoothness loss ℓsm")
    g.add_argument("--w-proxy", type=float, default=None, help="weight of the proxy loss")


def set_threads(threads: int | None) -> None:
    if threads:
        import torch

        torch.set_num_threads(threads)


def resolve_methods(bundle: Any, names: str, args: argparse.Namespace, presets: dict | None = None) -> list:
    """`presets` (edge_runtime.presets.load_presets of a --presets FILE) replace the bundle's of the same name."""
    from edge_runtime.methods import get_method, method_table, methods_from_manifest

    table = methods_from_manifest(bundle.manifest["presets"]) if bundle.manifest.get("presets") else \
        method_table(bundle.manifest["profile"]["name"])
    table = {**table, **(presets or {})}
    overrides = dict(lr=args.lr, inner_iter=args.inner_iter, w_z=args.w_z, w_sm=args.w_sm, w_proxy=args.w_proxy)
    return [get_method(n.strip(), table=table).with_overrides(**(overrides if n.strip() != "none" else {}))
            for n in names.split(",") if n.strip()]


def engine_factory(bundle: Any, args: argparse.Namespace):
    from edge_runtime.engine import Engine

    providers = args.providers.split(",") if args.providers else None

    def make(method, trial: int):
        return Engine(bundle, method, mode=args.mode, providers=providers, threads=args.threads,
                      budget_ms=args.budget_ms, predict_precision=args.precision)

    return make


def torch_factory(model_dir: str | Path, args: argparse.Namespace, bundle: Any = None):
    """The torch reference for `replay --backend torch`; refuses a model that is not the one `bundle` was
    exported from (other arch or weights, export/archs.check_matches_bundle)."""
    from export.archs import check_matches_bundle
    from export.model import load_model
    from export.torch_backend import TorchBackend

    model, heads = load_model(model_dir, getattr(args, "arch", None))
    if bundle is not None:
        check_matches_bundle(model, bundle.manifest, str(model_dir), str(bundle.path))

    def make(method, trial: int):
        return TorchBackend(model, heads, method, seed=trial, mode=args.mode)

    return make
