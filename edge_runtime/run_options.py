"""Every option of the device service (`proxytta run`), declared once.

From this one table come the command line (argparse), the TOML config schema with types and ranges, the
built-in defaults, the checks of merged values and `deploy/config.example.toml` (`render_config_example`, kept
in step by a test). The `[guard]` section is derived from `GuardConfig`'s fields, so a new guard field needs
only its range here (and without one it is still type-checked).
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import math
import re
import textwrap
from dataclasses import dataclass
from typing import Any, Iterable

from proxytta_edge.adapters.errors import KitError

from .guard import GuardConfig
from .monitor import RANGES as MONITOR_RANGES, MonitorConfig

MODES = ("adapt-then-predict", "low-latency")
PRECISIONS = ("fp32", "fp16", "int8")
_UNSET = object()


class OptionError(KitError):
    """A value outside its declared type or range; the message names where it came from."""


@dataclass(frozen=True)
class Option:
    name: str  # TOML key, attribute name; the flag is --name-with-dashes
    type: type  # str, int, float or bool (an int is accepted for a float)
    default: Any
    help: str
    section: str = "run"
    min: float | None = None
    max: float | None = None
    min_inclusive: bool = True
    max_inclusive: bool = True
    choices: tuple[str, ...] | None = None
    cli: bool = True  # has a command-line flag
    toml: bool = True  # may appear in the config file
    example: Any = _UNSET  # the config example's value; unset: the line is commented out with the default

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def range_text(self) -> str:
        if self.choices:
            return "one of " + ", ".join(self.choices)
        parts = []
        if self.min is not None:
            parts.append(f"{'≥' if self.min_inclusive else '>'} {self.min:g}")
        if self.max is not None:
            parts.append(f"{'≤' if self.max_inclusive else '<'} {self.max:g}")
        return " and ".join(parts)

    def problem(self, value: Any) -> str | None:
        """Why `value` is not acceptable, or None. None is always acceptable (= not set)."""
        if value is None:
            return None
        types: tuple[type, ...] = (int, float) if self.type is float else (self.type,)
        if not isinstance(value, types) or (isinstance(value, bool) and self.type is not bool):
            want = " or ".join(t.__name__ for t in types)
            return f"must be {want}, got {type(value).__name__} {value!r}"
        if self.choices and value not in self.choices:
            return f"must be {self.range_text()}, got {value!r}"
        if self.type in (int, float):
            if isinstance(value, float) and not math.isfinite(value):
                return f"must be a finite number, got {value!r}"
            low_bad = self.min is not None and (value < self.min if self.min_inclusive else value <= self.min)
            high_bad = self.max is not None and (value > self.max if self.max_inclusive else value >= self.max)
            if low_bad or high_bad:
                return f"must be {self.range_text()}, got {value!r}"
        return None


def _run_options() -> list[Option]:
    return [
        Option("bundle", str, None, "bundle folder (default: the shipped bundles/default)",
               example="/opt/proxytta/bundles/default"),
        Option("source", str, None, "source URI: oak://, cam:0, cam:FILE.mp4, "
               "cam:0+serial:///dev/ttyUSB0?model=ld06&extrinsics=FILE, or any recorded URI", example="oak://"),
        Option("method", str, "proxytta-fast", "adaptation method: none | lz | lz-lsm | proxytta-fast (fast "
               "bundle); proxytta | bn-adapt-loss (full bundle)", example="proxytta-fast"),
        Option("presets", str, None, "a JSON/TOML preset file (proxytta tune --presets) replacing the bundle's "
               "method presets"),
        Option("allow_unverified", bool, False, "run a bundle whose checks failed at export (its manifest's "
               "parity.ok is false); refused otherwise"),
        Option("mode", str, "adapt-then-predict", "adapt-then-predict (the paper's protocol) or low-latency (the "
               "last step's forward pass is the prediction: no extra pass)", choices=MODES,
               example="adapt-then-predict"),
        Option("threads", int, None, "intra-op threads for onnxruntime and torch", min=1, example=2),
        Option("providers", str, None, "onnxruntime execution providers, comma-separated (default "
               "CPUExecutionProvider; Jetson: CUDAExecutionProvider,CPUExecutionProvider)"),
        Option("budget_ms", float, None, "frame deadline in ms: skip or shorten adaptation to hold it", min=0,
               min_inclusive=False, example=250.0),
        Option("precision", str, "fp32", "precision of the predict graph (fp16/int8 need a bundle exported with "
               "them)", choices=PRECISIONS, example="fp32"),
        Option("state", str, None, "persist the adapted layer and optimiser here (atomically); resume from it "
               "after a restart; a refused file is moved aside to NAME.rejected-TIME",
               example="/var/lib/proxytta/state.safetensors"),
        Option("state_every", int, 100, "frames between state saves (and always at shutdown)", min=1, example=100),
        Option("record", str, None, "also record the incoming frames into this folder, one run folder per start "
               "(RECORD/run-NNNNNN, numbered by a sequence kept in the folder, not the clock; folder: format; "
               "folder:RECORD reads every run in start order; frames are dropped and "
               "counted when the disk falls behind)"),
        Option("predictions", str, None, "save each prediction as a 16-bit PNG (millimetres) in this folder, in "
               "the run's folder (PREDICTIONS/RUN/NNNNNN.png)"),
        Option("append", bool, False, "record and predictions: continue one recording and one numbering in the "
               "folders themselves across restarts, instead of a run folder per start"),
        Option("preview", str, None, "write a preview video (RGB | depth) to this .avi/.mp4 file"),
        Option("frames", int, None, "stop after N frames", min=1),
        Option("status_every_s", float, 1.0, "seconds between status lines", min=0, min_inclusive=False,
               example=1.0),
        Option("max_failures", int, 10, "frames in a row that may fail (onnxruntime, a bad frame) before run exits "
               "non-zero, so that the service manager restarts it", min=1, example=10),
        Option("config", str, None, "TOML config with everything run takes (deploy/config.example.toml); "
               "command-line options override it", toml=False),
    ]


def _method_options() -> list[Option]:
    sec = "method"
    return [
        Option("lr", float, None, "Adam learning rate", sec, min=0, min_inclusive=False),
        Option("inner_iter", int, None, "adaptation steps per frame", sec, min=0),
        Option("w_z", float, None, "weight of the sparse-depth loss ℓz", sec, min=0),
        Option("w_sm", float, None, "weight of the smoothness loss ℓsm", sec, min=0),
        Option("w_proxy", float, None, "weight of the proxy loss", sec, min=0),
    ]


# ranges of GuardConfig's fields; a field without one is type-checked only
_GUARD_RANGES: dict[str, dict[str, Any]] = {
    "window": dict(min=1), "warmup": dict(min=0), "loss_factor": dict(min=1), "frame_loss_factor": dict(min=1),
    "collapse_std_m": dict(min=0), "collapse_bound_frac": dict(min=0, min_inclusive=False, max=1),
}
_GUARD_EXAMPLE = ("enabled", "window", "warmup", "loss_factor")


def _field_comments(cls: type) -> dict[str, str]:
    """The trailing comment of each field in a dataclass's source: its help, written once, beside it."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    return {m.group(1): m.group(2).strip() for m in re.finditer(r"^\s+(\w+)\s*:[^#\n]*#\s*(.+)$", source, re.M)}


# ranges of MonitorConfig's fields: monitor.RANGES, the one declaration (MonitorConfig checks them too)
_MONITOR_RANGES: dict[str, dict[str, Any]] = {
    name: {k: v for k, v in (("min", lo), ("max", hi), ("min_inclusive", lo_in), ("max_inclusive", hi_in))
           if v is not None}
    for name, (lo, hi, lo_in, hi_in) in MONITOR_RANGES.items()}


def _dataclass_options(cls: type, section: str, ranges: dict[str, dict[str, Any]],
                       example: tuple[str, ...] = ()) -> list[Option]:
    """A config section from a dataclass's fields: names, types and defaults from the class, help from its
    field comments, ranges from `ranges`."""
    out = []
    comments = _field_comments(cls)
    for f in dataclasses.fields(cls):
        kind = {"bool": bool, "int": int, "float": float, "str": str}.get(str(f.type), type(f.default))
        text = "turn it on or off" if f.name == "enabled" else comments.get(f.name, f"{cls.__name__}.{f.name}")
        out.append(Option(f.name, kind, f.default, text, section, cli=False,
                          example=f.default if f.name in example else _UNSET, **ranges.get(f.name, {})))
    return out


SECTIONS = ("run", "method", "guard", "monitor")
OPTIONS: list[Option] = (_run_options() + _method_options()
                         + _dataclass_options(GuardConfig, "guard", _GUARD_RANGES, _GUARD_EXAMPLE)
                         + _dataclass_options(MonitorConfig, "monitor", _MONITOR_RANGES))
BY_SECTION: dict[str, dict[str, Option]] = {s: {o.name: o for o in OPTIONS if o.section == s} for s in SECTIONS}
ENGINE_OPTIONS = ("mode", "threads", "providers", "budget_ms", "precision")  # shared with replay and bench


@dataclass
class RunOptions:
    """The merged options of one service run (built-in defaults < config file < command line)."""

    run: dict[str, Any]
    overrides: dict[str, Any]  # [method]: overrides of the bundle's preset (only those set)
    guard: dict[str, Any]
    monitor: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __getattr__(self, name: str) -> Any:
        try:
            return self.__dict__["run"][name]
        except KeyError:
            raise AttributeError(name) from None

    def guard_config(self) -> GuardConfig:
        return GuardConfig(**self.guard)

    def monitor_config(self) -> MonitorConfig:
        return MonitorConfig(**self.monitor)

    @classmethod
    def defaults(cls) -> "RunOptions":
        sec = {s: {o.name: o.default for o in BY_SECTION[s].values()} for s in SECTIONS}
        return cls(sec["run"], {}, sec["guard"], sec["monitor"])


def check(section: str, name: str, value: Any, where: str) -> None:
    """OptionError naming `where` (a config line, a flag) when `value` does not fit the declaration."""
    opt = BY_SECTION[section][name]
    why = opt.problem(value)
    if why:
        raise OptionError(f"{where} {why}")


def add_arguments(p: argparse.ArgumentParser, names: Iterable[str] | None = None, *, section: str = "run",
                  defaults: bool = False, group: str | None = None) -> None:
    """Flags for the declared options (all CLI options of the section, or `names`). Values are parsed by type
    only; ranges are checked by `merge` / `check_namespace`, so an error is one line that names the flag.
    `defaults=False` leaves unset flags None, so a config file can fill them in."""
    target: Any = p.add_argument_group(group) if group else p
    for opt in BY_SECTION[section].values():
        if not opt.cli or (names is not None and opt.name not in names):
            continue
        kw: dict[str, Any] = dict(default=opt.default if defaults else None, help=opt.help, dest=opt.name)
        if opt.type is bool:
            kw["action"] = argparse.BooleanOptionalAction
        else:
            kw["type"] = opt.type
            if opt.choices:
                kw["choices"] = opt.choices
        target.add_argument(opt.flag, **kw)


def check_namespace(args: argparse.Namespace, section: str = "run") -> None:
    """Range-check the flags of `section` that an argparse namespace holds."""
    for opt in BY_SECTION[section].values():
        if opt.cli and getattr(args, opt.name, None) is not None:
            check(section, opt.name, getattr(args, opt.name), opt.flag)


def merge(args: argparse.Namespace, config: dict[str, dict[str, Any]] | None = None) -> RunOptions:
    """Built-in defaults, then the (already checked) config file, then the command line; every command-line
    value is range-checked here."""
    opts = RunOptions.defaults()
    config = config or {}
    opts.run.update({k: v for k, v in config.get("run", {}).items()})
    opts.overrides.update(config.get("method", {}))
    opts.guard.update(config.get("guard", {}))
    opts.monitor.update(config.get("monitor", {}))
    for section, target in (("run", opts.run), ("method", opts.overrides)):
        check_namespace(args, section)
        for opt in BY_SECTION[section].values():
            value = getattr(args, opt.name, None) if opt.cli else None
            if value is not None:
                target[opt.name] = value
    return opts


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)


def render_config_example() -> str:
    """deploy/config.example.toml, from the declarations."""
    lines = ["# proxytta run --config /etc/proxytta/config.toml",
             "# Everything `proxytta run` takes; command-line options override these. A wrong key, type or value",
             "# out of range is refused (with its line) before any device is opened. Generated from",
             "# edge_runtime/run_options.py (python -m proxytta_edge.edge_runtime.run_options > deploy/config.example.toml).",
             ""]
    heads = {"run": "", "method": "overrides of the bundle's preset for the chosen method",
             "guard": "the divergence guard: restore the source weights when adaptation runs away",
             "monitor": "the accuracy monitor: held-out tiles score the weights adaptation carried in against the source"}
    for section in SECTIONS:
        lines.append(f"[{section}]" + (f"  # {heads[section]}" if heads[section] else ""))
        for opt in BY_SECTION[section].values():
            if not opt.toml:
                continue
            rng = opt.range_text()
            note = opt.help + (f" [{rng}]" if rng and not opt.choices else "")
            lines += textwrap.wrap(note, 112, initial_indent="# ", subsequent_indent="#   ")
            if opt.example is not _UNSET:
                lines.append(f"{opt.name} = {_toml_value(opt.example)}")
            elif opt.default is not None:
                lines.append(f"# {opt.name} = {_toml_value(opt.default)}")
            else:
                lines.append(f"# {opt.name} = ...")
        lines.append("")
    return "\n".join(lines)



def bundle_methods(bundle: Any, presets: Any = None) -> dict[str, Any]:
    """The methods a run of `bundle` can choose: the bundle's presets (methods.method_table: the kit's built-in
    presets of a profile, where the manifest has none), with those of a preset file (`--presets`: its path, or
    the {name: MethodSpec} table edge_runtime.presets.load_presets read from it) on top."""
    from .methods import method_table, methods_from_manifest
    from .presets import load_presets

    m = bundle.manifest
    table = methods_from_manifest(m["presets"]) if m.get("presets") else method_table(m["profile"]["name"])
    if isinstance(presets, dict):
        table = {**table, **presets}
    elif presets:
        table = {**table, **load_presets(presets)}
    return table


def resolve_method(bundle: Any, name: str, overrides: dict[str, Any], presets: Any = None) -> Any:
    """The MethodSpec `name` with the (range-checked) overrides; `none` takes none (it does not adapt)."""
    from .methods import get_method

    for key, value in overrides.items():
        check("method", key, value, f"[method] {key}")
    spec = get_method(name.strip(), table=bundle_methods(bundle, presets))
    return spec.with_overrides(**(overrides if spec.name != "none" else {}))


if __name__ == "__main__":
    print(render_config_example(), end="")
