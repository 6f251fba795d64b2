"""Safetensors state files (weights + Adam state + JSON metadata), written atomically, refused clearly when
corrupt or mismatched. Used for the runtime's `--state FILE` and for training checkpoints."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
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


# -- an engine's state: everything a resumed engine needs to go on as if uninterrupted ----------------------
ENGINE_FORMAT = 1  # meta["engine"]["format"]; a state file without "engine" is from before (weights + Adam only)


def _snapshot_tensors(prefix: str, snap: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """A guard snapshot ({weights, optimizer state, bn_schedule_t}) as flat tensors + metadata."""
    tensors = {f"{prefix}w.{k}": v for k, v in snap["weights"].items()}
    for i, st in (snap["optimizer"] or {}).items():
        tensors.update({f"{prefix}opt.{i}.{k}": v for k, v in st.items()})
    return tensors, {"bn_schedule_t": snap["bn_schedule_t"], "optimizer": snap["optimizer"] is not None}


def _snapshot_from(prefix: str, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    weights = {k[len(prefix) + 2:]: v for k, v in tensors.items() if k.startswith(prefix + "w.")}
    opt: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith(prefix + "opt."):
            i, key = k[len(prefix) + 4:].split(".", 1)
            opt.setdefault(int(i), {})[key] = v.clone()
    return {"weights": weights, "optimizer": opt if meta["optimizer"] else None,
            "bn_schedule_t": int(meta["bn_schedule_t"] if "bn_schedule_t" in meta else meta["frames_adapted"])}


def save_engine_state(engine: Any, path: str | Path) -> None:
    """Weights and statistics, Adam's moments and step, and the engine's clock, BN schedule position, monitor
    (pause, back-off, pooled probes, sampler), guard (loss history, last good snapshot), low-latency pending
    update, budget estimates and counters."""
    tensors = engine.weights_state()
    guard, stats = engine.guard, engine.stats
    state: dict[str, Any] = {
        "format": ENGINE_FORMAT, "clock": engine.clock, "bn_schedule_t": engine.bn_schedule_t,
        "lr": engine.method.lr, "monitor": engine.monitor.state(),
        "guard": {"history": list(guard.history), "stable_run": guard.stable_run, "last_good_tried": guard.last_good_tried},
        "budget": {"step_ms": engine._step_ms, "predict_ms": engine._predict_ms},
        "stats": {k: getattr(stats, k) for k in stats.COUNTERS},
    }
    for name, snap in (("last_good", guard.last_good), ("pending", engine._pending)):
        if snap is not None:
            t, m = _snapshot_tensors(f"{name}.", snap)
            tensors.update(t)
            state[name] = m
    meta: dict[str, Any] = {**engine.state_identity(), "frames": stats.frames, "engine": state}
    if engine.optimizer is not None:
        opt_t, opt_meta = optimizer_tensors(engine.optimizer)
        tensors.update(opt_t)
        meta["optimizer"] = opt_meta
    save_state(path, tensors, meta)


def load_engine_state(engine: Any, path: str | Path) -> str | None:
    """Restore `engine` from a state file (StateError when it is not this bundle's, method's and variant's);
    returns a note for the user or None. The hyperparameters (lr, betas, eps) stay the ones this run was
    configured with; a file from before the engine's state was stored restores weights and Adam only."""
    tensors, meta = load_state(path)
    if meta.get("method") != engine.method.name:
        raise StateError(f"{path}: state was saved by method '{meta.get('method')}', this run uses "
                         f"'{engine.method.name}': a state resumes only the method that saved it")
    check_identity(path, meta, engine.state_identity())
    st = meta.get("engine")
    if st is not None and st.get("format") != ENGINE_FORMAT:
        raise StateError(f"{path}: engine state format {st.get('format')!r}, this kit reads {ENGINE_FORMAT} "
                         "(saved by a newer kit: resume with that version or delete the file)")
    weights = {k: v for k, v in tensors.items() if not k.startswith(("opt.", "last_good.", "pending."))}
    engine._load_weights(weights)
    notes = []
    if engine.optimizer is not None and "optimizer" in meta:
        load_optimizer_tensors(engine.optimizer, tensors, meta["optimizer"])
        saved = (meta["optimizer"].get("param_groups") or [{}])[0]
        if st is not None:
            saved = {**saved, "lr": st["lr"]}  # the file's lr carries its back-off; compare the method's
        g = {**engine.optimizer.param_groups[0], "lr": engine.method.lr}
        changed = [f"{k} {g[k]!r} (the state had {saved[k]!r})" for k in ("lr", "betas", "eps")
                   if k in saved and list(np.atleast_1d(saved[k])) != list(np.atleast_1d(g[k]))]
        if changed:
            notes.append("keeping the configured " + ", ".join(changed))
    if st is None:
        notes.append("a state file without the engine's schedule: monitor, BN schedule and counters start afresh")
        return "; ".join(notes) or None
    # everything is read before anything is set, so a malformed entry raises with the engine's schedule untouched
    # (Engine.load_state then starts afresh)
    clock = int(st["clock"])
    t = int(st["bn_schedule_t"] if "bn_schedule_t" in st else st["frames_adapted"])
    history = [float(x) for x in st["guard"]["history"]]
    stable_run, tried = int(st["guard"]["stable_run"]), bool(st["guard"]["last_good_tried"])
    last_good = _snapshot_from("last_good.", tensors, st["last_good"]) if "last_good" in st else None
    pending = _snapshot_from("pending.", tensors, st["pending"]) if "pending" in st else None
    budget = (st["budget"]["step_ms"], st["budget"]["predict_ms"])
    counters = {k: int(v) for k, v in st["stats"].items() if hasattr(engine.stats, k)}
    engine.monitor.load(st["monitor"])
    engine.clock, engine.bn_schedule_t = clock, t
    if engine.optimizer is not None:
        engine.optimizer.param_groups[0]["lr"] = engine.method.lr * engine.monitor.lr_scale
    engine.guard.restore({"history": history, "stable_run": stable_run, "last_good": last_good,
                          "last_good_tried": tried})
    engine._pending = pending
    engine._step_ms, engine._predict_ms = budget
    for k, v in counters.items():
        setattr(engine.stats, k, v)
    return "; ".join(notes) or None
