"""Safetensors state files (weights + Adam state + JSON metadata), written atomically, refused clearly when
corrupt or mismatched. Used for the runtime's `--state FILE` and for training checkpoints."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import torch

from proxytta_edge.adapters.atomic import atomic_path, fsync_dir
from proxytta_edge.adapters.errors import KitError

FORMAT = "proxytta-state/1"


class StateError(KitError):
    pass


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Adam's per-parameter tensors under flat names, and its scalar state as JSON-able metadata."""
    tensors: dict[str, torch.Tensor] = {}
    sd = opt.state_dict()
    for pid, st in sd["state"].items():
        for key, val in st.items():
            if torch.is_tensor(val):
                tensors[f"opt.{pid}.{key}"] = val.detach().contiguous().clone()
    meta = {"param_groups": sd["param_groups"]}
    return tensors, meta


def load_optimizer_tensors(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, val in tensors.items():
        if not name.startswith("opt."):
            continue
        _, pid, key = name.split(".", 2)
        state.setdefault(int(pid), {})[key] = val
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def save_state(path: str | Path, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    from safetensors.torch import save_file

    with atomic_path(path) as tmp:
        save_file({k: v.detach().contiguous() for k, v in tensors.items()}, str(tmp),
                  metadata={"format": FORMAT, "meta": json.dumps(meta)})


def load_state(path: str | Path, expect: dict[str, Any] | None = None) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a state file; `expect` lists metadata keys that must match (e.g. the bundle hash and method)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise StateError(f"{path}: no such state file")
    try:
        with safe_open(str(path), framework="pt") as fh:
            header = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as exc:  # safetensors raises several types for a damaged file
        raise StateError(f"{path}: corrupt state file ({type(exc).__name__}: {str(exc)[:80]})") from None
    if header.get("format") != FORMAT:
        raise StateError(f"{path}: not a proxytta state file (format {header.get('format')!r}, expected {FORMAT!r})")
    try:
        meta = json.loads(header.get("meta", "{}"))
    except ValueError:
        raise StateError(f"{path}: corrupt state file (its metadata is not JSON)") from None
    check_identity(path, meta, expect or {})
    return tensors, meta


def check_identity(path: str | Path, meta: dict[str, Any], expect: dict[str, Any]) -> None:
    """StateError unless every key of `expect` has the same value in the file's metadata."""
    for key, want in expect.items():
        if meta.get(key) != want:
            raise StateError(f"{path}: state was saved for {key}={meta.get(key)!r}, this run has {key}={want!r}")


def move_aside(path: str | Path) -> Path:
    """Rename a refused state file to NAME.rejected-YYYYmmdd-HHMMSS (never overwriting an earlier one), so the
    next save cannot destroy a state the user may still want; returns the new path."""
    path = Path(path)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    target = path.with_name(f"{path.name}.rejected-{stamp}")
    k = 1
    while target.exists():
        target = path.with_name(f"{path.name}.rejected-{stamp}-{k}")
        k += 1
    os.replace(path, target)
    fsync_dir(path.parent)
    return target
