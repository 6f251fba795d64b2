"""What the commands share: the shipped defaults, engine/method options, and backend factories."""
from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
HOME_ENV = "PROXYTTA_HOME"  # a folder holding bundles/default and models/default, searched first


def shipped(kind: str) -> Path:
    """The shipped default bundle (`kind` "bundles") or model ("models"), wherever the kit is installed. Searched
    in order: $PROXYTTA_HOME/KIND/default; the checkout (an editable install); the package data of an installed
    wheel (proxytta_edge/KIND/default, in site-packages); PREFIX/KIND/default of deploy/install.sh and the
    Dockerfiles (/opt/proxytta). The first that exists; else the checkout's path, which the loader then names."""
    here = Path(__file__).resolve().parent
    home = os.environ.get(HOME_ENV)
    candidates = [Path(home) / kind / "default"] if home else []
    candidates += [REPO / kind / "default", here / kind / "default", Path("/opt/proxytta") / kind / "default"]
    return next((c for c in candidates if (c / ("manifest.json" if kind == "bundles" else "config.json")).is_file()),
                REPO / kind / "default")


DEFAULT_BUNDLE = shipped("bundles")
DEFAULT_MODEL = shipped("models")
# the built-in sample: a synthetic indoor stream with fog, a domain the model was not trained on
SAMPLE_STREAM = "synthetic:indoor?shift=fog&strength=0.6&frames=30&seed=2024"


def source_model(bundle: Any, given: str | None = None) -> Path:
    """The torch model a bundle was exported from, for bench, replay's torch backend and its report: `--model`,
    else the model folder (in the bundle's checkout or beside the shipped default) whose weights the manifest
    names, else the shipped default model (whose mismatch the torch side then names)."""
    from proxytta_edge.edge_runtime.bundle import find_source_model

    return find_source_model(bundle, given, [DEFAULT_MODEL.parent]) or DEFAULT_MODEL


def add_engine_arguments(p: argparse.ArgumentParser, with_defaults: bool = True) -> None:
    """The engine options replay and bench share with run, from run's declaration (edge_runtime.run_options).
    `with_defaults=False` leaves unset options as None, so a config file can fill them in."""
    from proxytta_edge.edge_runtime.run_options import ENGINE_OPTIONS, add_arguments

    add_arguments(p, ENGINE_OPTIONS, section="run", defaults=with_defaults)


def add_method_arguments(p: argparse.ArgumentParser) -> None:
    from proxytta_edge.edge_runtime.run_options import add_arguments

    add_arguments(p, section="method", group="method overrides (default: the bundle's presets)")


def check_engine_arguments(args: argparse.Namespace) -> None:
    """Range-check the engine and method flags (a one-line error naming the flag, e.g. --threads 0)."""
    from proxytta_edge.edge_runtime.run_options import ENGINE_OPTIONS, check

    for name in ENGINE_OPTIONS:
        if getattr(args, name, None) is not None:
            check("run", name, getattr(args, name), "--" + name.replace("_", "-"))
    for name in METHOD_OVERRIDES:
        if getattr(args, name, None) is not None:
            check("method", name, getattr(args, name), "--" + name.replace("_", "-"))


METHOD_OVERRIDES = ("lr", "inner_iter", "w_z", "w_sm", "w_proxy")


def set_threads(threads: int | None) -> None:
    if threads:
        import torch

        torch.set_num_threads(threads)


def resolve_methods(bundle: Any, names: str, args: argparse.Namespace, presets: Any = None) -> list:
    """The named methods with the command line's overrides; `presets`: a preset file's path or its loaded
    {name: MethodSpec} table, over the bundle's presets."""
    from proxytta_edge.edge_runtime.run_options import resolve_method

    check_engine_arguments(args)
    overrides = {k: getattr(args, k, None) for k in METHOD_OVERRIDES}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return [resolve_method(bundle, n, overrides, presets) for n in names.split(",") if n.strip()]


def engine_factory(bundle: Any, args: argparse.Namespace):
    from proxytta_edge.edge_runtime.engine import Engine
    from proxytta_edge.edge_runtime.monitor import MonitorConfig

    check_engine_arguments(args)
    providers = args.providers.split(",") if args.providers else None
    monitor = MonitorConfig(every=0) if getattr(args, "no_monitor", False) else None

    def make(method, trial: int):
        return Engine(bundle, method, mode=args.mode, providers=providers, threads=args.threads,
                      budget_ms=args.budget_ms, predict_precision=args.precision, monitor=monitor)

    return make


def torch_factory(model_dir: str | Path, args: argparse.Namespace, bundle: Any = None):
    """The torch reference for `replay --backend torch`; refuses a model that is not the one `bundle` was
    exported from (other arch or weights, export/archs.check_matches_bundle)."""
    from proxytta_edge.export.archs import check_matches_bundle
    from proxytta_edge.export.model import load_model
    from proxytta_edge.export.torch_backend import TorchBackend

    model, heads = load_model(model_dir, getattr(args, "arch", None))
    if bundle is not None:
        check_matches_bundle(model, bundle.manifest, str(model_dir), str(bundle.path))

    def make(method, trial: int):
        return TorchBackend(model, heads, method, seed=trial, mode=args.mode)

    return make
