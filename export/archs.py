"""Networks by name or import path (`--arch`), and the identity of a model's weights.

`--arch edgedc` / `--arch msgchn` / `--arch mobilenet-dc` name the kit's networks; `--arch package.module:Class` any class that implements
the contract of export/model.py (docs/BRING_YOUR_OWN_NETWORK.md): built as `Class(ModelConfig)`, from the
config.json saved beside its weights, whose `arch` field holds the name or path."""
from __future__ import annotations

import importlib
import os
import sys
from typing import Any

import torch

from proxytta_edge.adapters.errors import KitError

ARCHS = {"edgedc": "proxytta_edge.export.model:EdgeDC", "msgchn": "proxytta_edge.export.msgchn:MSGCHN",
         "mobilenet-dc": "proxytta_edge.export.mobilenet_dc:MobileNetDC"}
CONTRACT = ("encode", "adapt", "decode", "proxy_feature", "decoder_modules", "decoder_batchnorms", "null_image")


def network_class(arch: str, where: str = "--arch") -> type:
    """The class an arch names; a clear error for an unknown name, a bad path or a class missing the contract."""
    path = ARCHS.get(arch, arch)
    if ":" not in path:
        raise KitError(f"{where}: unknown arch '{arch}' (known: {', '.join(ARCHS)}, or package.module:Class)")
    mod_name, _, cls_name = path.partition(":")
    try:
        module = _import(mod_name)
    except ImportError as exc:
        raise KitError(f"{where}: arch '{arch}': cannot import module '{mod_name}' ({exc})") from None
    cls = getattr(module, cls_name, None)
    if not isinstance(cls, type) or not issubclass(cls, torch.nn.Module):
        raise KitError(f"{where}: arch '{arch}': '{cls_name}' is not a torch.nn.Module class in {mod_name}")
    missing = [m for m in CONTRACT if not callable(getattr(cls, m, None))]
    if missing:
        raise KitError(f"{where}: arch '{arch}' lacks {', '.join(missing)} (see docs/BRING_YOUR_OWN_NETWORK.md)")
    return cls


def _import(name: str):
    """Import a module; a package in the current directory counts too (the `proxytta` script's own sys.path
    does not hold it, `python -m` does)."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError:
        if os.getcwd() in sys.path:
            raise
        sys.path.append(os.getcwd())
        return importlib.import_module(name)


def build_network(cfg: Any, where: str = "--arch") -> torch.nn.Module:
    """Construct `cfg.arch` from the config; checks the attributes the exporter and the heads rely on."""
    cls = network_class(cfg.arch, where)
    try:
        model = cls(cfg)
    except (TypeError, ValueError, KeyError) as exc:
        raise KitError(f"{where}: arch '{cfg.arch}' could not be built from its config ({exc})") from None
    for attr in ("adapter", "profile", "proxy_channels"):
        if not hasattr(model, attr):
            raise KitError(f"{where}: arch '{cfg.arch}' has no attribute '{attr}' (see docs/BRING_YOUR_OWN_NETWORK.md)")
    return model


def weights_sha256(model: torch.nn.Module) -> str:
    """The identity of the weights a bundle was exported from (edge_runtime.bundle.weights_sha256 of the state
    dict), independent of how the file was written."""
    from proxytta_edge.edge_runtime.bundle import weights_sha256 as tensors_sha256

    return tensors_sha256({k: t.detach().cpu().numpy() for k, t in model.state_dict().items()})


def check_matches_bundle(model: torch.nn.Module, manifest: dict, model_dir: str, bundle_dir: str) -> None:
    """Refuse a torch model that is not the one the bundle was exported from (another arch or other weights)."""
    m = manifest.get("model", {})
    want_arch, want_sha = m.get("arch"), m.get("weights_sha256")
    if want_arch is None or want_sha is None:
        return  # a bundle from before the manifest recorded them: nothing to compare with
    arch = getattr(model.cfg, "arch", "edgedc")
    if arch != want_arch:
        raise KitError(f"{model_dir}: arch '{arch}' but {bundle_dir} was exported from arch '{want_arch}'")
    got = weights_sha256(model)
    if got != want_sha:
        raise KitError(f"{model_dir}: weights sha256 {got[:12]}… differ from those {bundle_dir} was exported from "
                       f"({want_sha[:12]}…); pass the matching --model or re-export the bundle")
