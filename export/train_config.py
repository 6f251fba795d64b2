"""Training configs: a TOML file (or a shipped preset, which is one) read into a TrainPreset and the run's
options, every key checked before any work starts. docs/TRAINING.md describes the keys.

The file mirrors TrainPreset: its top-level keys are the preset's fields, `[stage0]`, `[stage_a]`, `[stage_b]`
its StageConfigs, `[model]` the network's ModelConfig (arch, width, ...), `[run]` how to run it (device,
precision, loader, workers). Sources are the kit's URIs, as strings or `{uri = "...", weight = 0.3}` tables;
`{real}` is the shared real-data folder, `{repo}` the kit's own folder (where models/ lives)."""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from proxytta_edge.adapters.errors import KitError

PRESET_DIR = Path(__file__).resolve().parent / "presets"
STAGES = ("0", "a", "b")
DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("auto", "fp32", "bf16", "fp16")


@dataclass
class RunOptions:
    """How a config runs, not what it trains: never part of the recipe's figures."""

    device: str = "auto"  # auto: cuda when available
    precision: str = "auto"  # auto: bf16 (fp16 where bf16 is unsupported) on CUDA, fp32 on the CPU
    loader: str = "auto"  # memory | stream | auto (train_data.MEMORY_FRAMES_MAX)
    workers: int = 0  # DataLoader worker processes (0: batches made in the training process)


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def preset_path(name: str) -> Path:
    path = PRESET_DIR / f"{name}.toml"
    if not path.is_file():
        raise KitError(f"unknown preset '{name}' (known: {', '.join(preset_names())})")
    return path


def load_config(path: str | Path) -> tuple[Any, RunOptions]:
    """Parse and check a config file: (TrainPreset, RunOptions). Sources are not opened here (check_sources)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise KitError(f"{path}: no such config file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise KitError(f"{path}: cannot read the config file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise KitError(f"{path}: not valid TOML ({exc})") from None
    return from_dict(data, str(path))


def from_dict(data: dict[str, Any], where: str) -> tuple[Any, RunOptions]:
    from .model import ModelConfig
    from .train_recipe import StageConfig, TrainPreset

    defaults = TrainPreset(name=Path(where).stem)
    known = {f.name for f in fields(TrainPreset)} | {"run"}
    _refuse_unknown(data, known, where, "")
    kw: dict[str, Any] = {}
    for f in fields(TrainPreset):
        if f.name not in data or f.name in ("train_weights",):
            continue
        val = data[f.name]
        if f.name in ("stage0", "stage_a", "stage_b"):
            kw[f.name] = _dataclass(StageConfig, val, where, f.name, getattr(defaults, f.name))
        elif f.name == "model":
            kw["model"] = _model_table(val, where, ModelConfig)
        elif f.name in ("train", "val"):
            uris, weights = _sources(val, where, f.name, weighted=f.name == "train")
            kw[f.name] = uris
            if f.name == "train":
                kw["train_weights"] = weights
        else:
            kw[f.name] = _value(val, getattr(defaults, f.name), where, f.name)
    if "init" in kw and "model" not in kw:  # the network is the init folder's own
        kw["model"] = init_model_config(kw["init"], f"{where}: init")
    run = _dataclass(RunOptions, data.get("run", {}), where, "run", RunOptions())
    preset = replace(defaults, **kw)
    check_preset(preset, where)
    check_run(run, where)
    return preset, run


def _refuse_unknown(table: dict, known: set[str], where: str, section: str) -> None:
    unknown = sorted(set(table) - known)
    if unknown:
        at = f" [{section}]" if section else ""
        raise KitError(f"{where}:{at} unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")


def _value(val: Any, default: Any, where: str, key: str) -> Any:
    """`val` checked against the type of the field's default."""
    def bad(expected: str) -> KitError:
        return KitError(f"{where}: {key} = {val!r}: expected {expected}")

    if key == "crop":
        if val is False or val == [] or val == "none":
            return None
        if not (isinstance(val, list) and len(val) == 2 and all(isinstance(v, int) and v > 0 for v in val)):
            raise bad("[HEIGHT, WIDTH] in pixels, or false for whole frames")
        return tuple(val)
    if key == "size":
        if not (isinstance(val, list) and len(val) == 2 and all(isinstance(v, int) and v > 0 for v in val)):
            raise bad("[HEIGHT, WIDTH] in pixels")
        return tuple(val)
    if key == "stages":
        if not (isinstance(val, list) and val and all(v in STAGES for v in val) and len(set(val)) == len(val)):
            raise bad(f"a list of stages from {list(STAGES)}")
        return tuple(s for s in STAGES if s in val)
    if key == "init":
        if not isinstance(val, str) or not val:
            raise bad("a model folder (a path)")
        return val
    if isinstance(default, bool):
        if not isinstance(val, bool):
            raise bad("true or false")
        return val
    if isinstance(default, int):
        if isinstance(val, bool) or not isinstance(val, int):
            raise bad("an integer")
        return val
    if isinstance(default, float):
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise bad("a number")
        return float(val)
    if isinstance(default, str):
        if not isinstance(val, str):
            raise bad("a string")
        return val
    return val


def _dataclass(cls: type, table: Any, where: str, section: str, default: Any) -> Any:
    if not isinstance(table, dict):
        raise KitError(f"{where}: {section} must be a table ([{section}] with its keys)")
    _refuse_unknown(table, {f.name for f in fields(cls)}, where, section)
    return replace(default, **{k: _value(v, getattr(default, k), where, f"{section}.{k}") for k, v in table.items()})


def _model_table(table: Any, where: str, model_cls: type) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise KitError(f"{where}: model must be a table ([model] with arch, width, ...)")
    known = {f.name for f in fields(model_cls)} - {"profile"}
    _refuse_unknown(table, known, where, "model")
    default = model_cls()
    out = {}
    for k, v in table.items():
        if k == "extra":
            if not isinstance(v, dict):
                raise KitError(f"{where}: model.extra must be a table")
            out[k] = v
        elif k == "dilations":
            if not (isinstance(v, list) and all(isinstance(d, int) and d > 0 for d in v)):
                raise KitError(f"{where}: model.dilations = {v!r}: expected a list of positive integers")
            out[k] = tuple(v)
        else:
            out[k] = _value(v, getattr(default, k), where, f"model.{k}")
    return out


def _sources(val: Any, where: str, key: str, weighted: bool) -> tuple[list[str], tuple[float, ...] | None]:
    if not isinstance(val, list) or not val:
        raise KitError(f"{where}: {key} must be a non-empty list of source URIs")
    uris, weights = [], []
    for i, item in enumerate(val):
        at = f"{key}[{i}]"
        if isinstance(item, str):
            uris.append(item)
            weights.append(None)
            continue
        if not isinstance(item, dict) or "uri" not in item:
            raise KitError(f"{where}: {at}: expected a URI string or {{uri = \"...\", weight = W}}")
        _refuse_unknown(item, {"uri", "weight"} if weighted else {"uri"}, where, at)
        w = item.get("weight")
        if w is not None and (isinstance(w, bool) or not isinstance(w, (int, float)) or w <= 0):
            raise KitError(f"{where}: {at}.weight = {w!r}: expected a positive number")
        uris.append(_value(item["uri"], "", where, f"{at}.uri"))
        weights.append(None if w is None else float(w))
    given = [w is not None for w in weights]
    if any(given) and not all(given):
        raise KitError(f"{where}: {key}: give every source a weight, or none (then every frame counts the same)")
    return uris, (tuple(weights) if all(given) else None)


def _one_of(value: str, choices, key: str, where: str) -> None:
    if value not in choices:
        raise KitError(f"{where}: {key} '{value}' is not one of {tuple(choices)}")


def check_preset(preset: Any, where: str) -> None:
    """The values a config can get wrong, refused before the first step (not after an hour of stage 0)."""
    from .archs import network_class
    from .losses import SUPERVISED_LOSSES
    from .train_recipe import ADAPTER_INITS
    from .train_data import SAMPLINGS

    _one_of(preset.adapter_init, ADAPTER_INITS, "adapter_init", where)
    _one_of(preset.loss, SUPERVISED_LOSSES, "loss", where)
    _one_of(preset.sampling, SAMPLINGS, "sampling", where)
    if not preset.train or not preset.val:
        raise KitError(f"{where}: train and val each need at least one source URI")
    if preset.batch < 1:
        raise KitError(f"{where}: batch must be at least 1")
    for name in ("stage0", "stage_a", "stage_b"):
        st = getattr(preset, name)
        if st.epochs < 1 or st.steps_per_epoch < 1 or st.lr <= 0:
            raise KitError(f"{where}: [{name}] needs epochs ≥ 1, steps_per_epoch ≥ 1 and lr > 0")
    if preset.train_weights is not None and len(preset.train_weights) != len(preset.train):
        raise KitError(f"{where}: {len(preset.train_weights)} weights for {len(preset.train)} train sources")
    if "0" not in preset.stages and not preset.init:
        raise KitError(f"{where}: stages {list(preset.stages)} skip stage 0, so they need init = a model folder")
    network_class(preset.model.get("arch", "edgedc"), where=f"{where}: model.arch")
    if preset.init:
        from .train_recipe import resolve_path

        folder = resolve_path(preset.init)
        if not (folder / "model.safetensors").is_file():
            raise KitError(f"{where}: init '{preset.init}': {folder} is not a model folder (no model.safetensors)")


def check_run(run: RunOptions, where: str) -> None:
    from .train_data import LOADERS

    _one_of(run.device, DEVICES, "run.device", where)
    _one_of(run.precision, PRECISIONS, "run.precision", where)
    _one_of(run.loader, LOADERS, "run.loader", where)
    if run.workers < 0:
        raise KitError(f"{where}: run.workers must be 0 or more")


def init_model_config(init: str, where: str) -> dict[str, Any]:
    """The [model] table of an init model folder (its config.json), for a config that names no network."""
    import json

    from .train_recipe import resolve_path

    folder = resolve_path(init)
    cfg = folder / "config.json"
    if not cfg.is_file() or not (folder / "model.safetensors").is_file():
        raise KitError(f"{where}: init '{init}': {folder} is not a model folder (config.json and "
                       "model.safetensors)")
    try:
        d = json.loads(cfg.read_text())
    except ValueError as exc:
        raise KitError(f"{cfg}: not a model config ({exc})") from None
    d.pop("profile", None)
    if "dilations" in d:
        d["dilations"] = tuple(d["dilations"])
    return d


def as_toml(preset: Any, run: RunOptions | None = None) -> str:
    """A preset written back as a config file (what `proxytta train --print-config` shows)."""
    d = dataclasses.asdict(preset)
    lines: list[str] = []
    tables: dict[str, dict] = {}
    for k, v in d.items():
        if k == "train_weights":
            continue
        if isinstance(v, dict):
            tables[k] = v
            continue
        if k == "train" and preset.train_weights is not None:
            items = ", ".join(f'{{uri = {_toml(u)}, weight = {w!r}}}' for u, w in zip(v, preset.train_weights))
            lines.append(f"train = [{items}]")
            continue
        if v is None:
            if k == "crop":
                lines.append("crop = false")
            continue
        lines.append(f"{k} = {_toml(v)}")
    if run is not None:
        tables["run"] = dataclasses.asdict(run)
    for name, table in tables.items():
        lines += ["", f"[{name}]"] + [f"{k} = {_toml(v)}" for k, v in table.items() if not isinstance(v, dict)]
        for k, v in table.items():
            if isinstance(v, dict):
                lines += ["", f"[{name}.{k}]"] + [f"{kk} = {_toml(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def _toml(v: Any) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    raise TypeError(v)
