"""`proxytta train`: source-domain stages 0, a, b from a config file or a shipped preset, then the model card.
Under torchrun every process runs this command; rank 0 writes the model folder, its log and its card."""
from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import replace
from typing import Any

from proxytta_edge.adapters.errors import KitError


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--config", default=None, help="a training config (TOML; keys: docs/TRAINING.md)")
    src.add_argument("--preset", default=None, help="a shipped config by name (export/presets/NAME.toml; default: "
                     "default): default (the shipped models/default), guided, camera, camera-reg, camera-reg-cont, "
                     "camera-reg-robust, mobilenet-dc, smoke, msgchn, sim2real or tiny (seconds)")
    p.add_argument("--out", required=True, help="model folder to write (weights, config, card, log, checkpoints)")
    g = p.add_argument_group("recipe (each overrides the config's key)")
    g.add_argument("--train", action="append", default=None, metavar="URI",
                   help="a training source (repeat for several; replaces the config's list; weights: in the file)")
    g.add_argument("--val", action="append", default=None, metavar="URI", help="a validation source (repeatable)")
    g.add_argument("--arch", default=None, help="the network: edgedc, msgchn, mobilenet-dc or package.module:Class "
                   "(default: the config's); its config.json records it")
    g.add_argument("--init", default=None, metavar="MODEL", help="start from this model folder; with --stages a,b "
                   "it prepares that network as it is (its config.json gives the network unless --arch is given)")
    g.add_argument("--stages", default=None, help="the stages to run, e.g. 0,a,b (default) or a,b")
    g.add_argument("--crop", default=None, metavar="HxW", help="training crop, or 'none' for whole frames")
    g.add_argument("--batch", type=int, default=None, help="global batch size (split over torchrun's processes)")
    g.add_argument("--epochs", default=None, metavar="N|S=N,...", help="epochs of every stage, or per stage (0=8,a=2)")
    g.add_argument("--steps", default=None, metavar="N|S=N,...", help="steps per epoch, for every stage or per stage")
    g.add_argument("--lr", default=None, metavar="X|S=X,...", help="learning rate, for every stage or per stage")
    g.add_argument("--augment", choices=("none", "photometric", "full"), default=None,
                   help="colour augmentation (photometric) or that plus per-sample sparse patterns (full)")
    g.add_argument("--misalign", type=float, default=None, metavar="PX", help="shift colour up to PX against depth")
    g.add_argument("--seed", type=int, default=None, help="override the config's seed")
    g.add_argument("--adapter-init", choices=("kaiming", "identity"), default=None,
                   help="how m_φ starts stage a: kaiming (the official code) or identity (stage 0's accuracy)")
    g.add_argument("--sampling", choices=("auto", "per-step", "per-sample"), default=None,
                   help="how a step's batch is drawn (docs/TRAINING.md; auto: per-step in one process)")
    r = p.add_argument_group("how to run")
    r.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None, help="default: the config's (auto)")
    r.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default=None,
                   help="mixed precision on CUDA (auto: bf16 where supported, else fp16); the CPU trains in fp32")
    r.add_argument("--loader", choices=("auto", "memory", "stream"), default=None,
                   help="frames held in memory or read from disk by the workers (auto: by the number of frames)")
    r.add_argument("--workers", type=int, default=None, help="DataLoader worker processes (0: in the trainer)")
    r.add_argument("--threads", type=int, default=None, help="torch threads per process (default: all cores)")
    r.add_argument("--stop-after", default=None, metavar="STAGE:EPOCH",
                   help="stop after that epoch's checkpoint (e.g. 0:3), for time-limited jobs; rerun to resume")
    r.add_argument("--print-config", action="store_true", help="print the resolved config (TOML) and exit")
    r.add_argument("--no-card", action="store_true", help="skip the model-card measurements")


def _per_stage(spec: str, flag: str, cast: type) -> dict[str, Any]:
    """`N` (every stage) or `0=N,a=M`: {stage field: value}."""
    fields = {"0": "stage0", "a": "stage_a", "b": "stage_b"}
    try:
        if "=" not in spec:
            return {f: cast(spec) for f in fields.values()}
        out = {}
        for part in spec.split(","):
            stage, _, val = part.partition("=")
            if stage.strip() not in fields:
                raise ValueError(f"unknown stage '{stage}'")
            out[fields[stage.strip()]] = cast(val)
        return out
    except ValueError as exc:
        raise KitError(f"{flag} '{spec}': expected a value or STAGE=VALUE,... with stages 0, a, b ({exc})") from None


def resolve(args: argparse.Namespace) -> tuple[Any, Any, str]:
    """The config the flags describe: (TrainPreset, RunOptions, where), checked."""
    from .train_config import check_preset, check_run, init_model_config, load_config, preset_path

    path = args.config or preset_path(args.preset or "default")
    preset, run = load_config(path)
    where = str(args.config or f"preset {args.preset or 'default'}")
    kw: dict[str, Any] = {}
    if args.train:
        kw["train"], kw["train_weights"] = list(args.train), None
    if args.val:
        kw["val"] = list(args.val)
    if args.init:
        kw["init"] = args.init
        if not args.arch:  # the network is the init folder's own
            kw["model"] = init_model_config(args.init, "--init")
    if args.arch:
        kw["model"] = {**kw.get("model", preset.model), "arch": args.arch}
    if args.stages:
        kw["stages"] = tuple(s for s in ("0", "a", "b") if s in args.stages.replace(" ", "").split(","))
        if not kw["stages"] or len(kw["stages"]) != len(args.stages.split(",")):
            raise KitError(f"--stages '{args.stages}': expected stages from 0, a, b separated by commas")
    if args.crop:
        if args.crop.lower() == "none":
            kw["crop"] = None
        else:
            try:
                h, w = (int(x) for x in args.crop.lower().split("x"))
            except ValueError:
                raise KitError(f"--crop '{args.crop}': expected HxW (e.g. 128x160) or none") from None
            kw["crop"] = (h, w)
    for flag, key in (("batch", "batch"), ("seed", "seed"), ("adapter_init", "adapter_init"),
                      ("misalign", "misalign"), ("sampling", "sampling")):
        if getattr(args, flag) is not None:
            kw[key] = getattr(args, flag)
    if args.augment is not None:
        kw["augment"], kw["photometric"] = args.augment == "full", args.augment == "photometric"
    stages = {f: getattr(preset, f) for f in ("stage0", "stage_a", "stage_b")}
    for flag, key, cast in (("epochs", "epochs", int), ("steps", "steps_per_epoch", int), ("lr", "lr", float)):
        spec = getattr(args, flag)
        if spec is not None:
            for f, v in _per_stage(spec, f"--{flag}", cast).items():
                stages[f] = replace(stages[f], **{key: v})
    preset = replace(preset, **kw, **stages)
    run = replace(run, **{k: getattr(args, k) for k in ("device", "precision", "loader", "workers")
                          if getattr(args, k) is not None})
    check_preset(preset, where)
    check_run(run, where)
    return preset, run, where


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import torch

    from .card import measure, write_card
    from .model import load_model
    from .train import FrameBank, StopTraining, train
    from .train_config import as_toml

    if args.threads:
        torch.set_num_threads(args.threads)
    preset, opts, _where = resolve(args)
    if args.print_config:
        print(as_toml(preset, opts), end="")
        return 0
    stop_after = None
    if args.stop_after:
        stage, _, epoch = args.stop_after.partition(":")
        if stage not in ("0", "a", "b") or not epoch.isdigit():
            raise KitError(f"--stop-after '{args.stop_after}': expected STAGE:EPOCH, e.g. 0:3")
        stop_after = (stage, int(epoch))
    try:
        summary = train(preset, args.out, run=opts, stop_after=stop_after)
    except StopTraining as exc:
        print(f"proxytta train: {exc}")
        return 0
    if summary is None:  # not rank 0: the model folder is rank 0's
        return 0
    out = Path(args.out)
    print(f"trained in {summary['train_seconds'] / 60:.1f} min; source validation MAE {summary['val']['mae_mm']:.1f} mm, "
          f"RMSE {summary['val']['rmse_mm']:.1f} mm")
    if not args.no_card:
        model, heads = load_model(out)
        figures = measure(model, FrameBank(preset.val, progress=False), heads)
        source = f"--config {args.config}" if args.config else f"--preset {args.preset or 'default'}"
        command = "proxytta " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[0].endswith("proxytta") \
            else f"proxytta train {source} --out {args.out}"
        print(write_card(out, command, summary, figures, arch_name=type(model).__name__))
    print(f"next: proxytta export --model {out} --height {preset.size[0]} --width {preset.size[1]} "
          f"--out bundles/{out.name}")
    return 0
