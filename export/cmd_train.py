"""`proxytta train`: source-domain stages 0, a, b, then the model card."""
from __future__ import annotations

import argparse
import shlex
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="default", help="training preset: default (the shipped models/default: "
                   "EdgeDC, synthetic + 7-Scenes, 240×320), guided (EdgeDC with image-guided propagation and "
                   "augmentation), camera (guided, warm-started from models/default), camera-reg (camera on "
                   "registered 7-Scenes colour), camera-reg-cont (models/camera trained on, on registered colour, "
                   "m_φ from the identity), camera-reg-robust (camera-reg-cont with colour misaligned and blurred "
                   "per sample), mobilenet-dc (the ImageNet-pretrained MobileNetV2 encoder, fine-tuned; needs the weights "
                   "folder, docs/PRETRAINED.md), smoke (the guided recipe in minutes), msgchn, sim2real (synthetic "
                   "only) or tiny (seconds)")
    p.add_argument("--out", required=True, help="model folder to write (weights, config, card, log, checkpoints)")
    p.add_argument("--arch", default=None, help="the network to train: edgedc, msgchn, mobilenet-dc or package.module:Class "
                   "(default: the preset's); its config.json records it")
    p.add_argument("--seed", type=int, default=None, help="override the preset's seed")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    p.add_argument("--adapter-init", choices=("kaiming", "identity"), default=None,
                   help="how m_φ starts stage a (default: the preset's): kaiming (the official code) or identity "
                   "(stage a starts at the backbone's accuracy)")
    p.add_argument("--no-card", action="store_true", help="skip the model-card measurements")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import torch

    from .card import measure, write_card
    from .model import load_model
    from .train import FrameBank, get_preset, train

    if args.threads:
        torch.set_num_threads(args.threads)
    preset = get_preset(args.preset, seed=args.seed, adapter_init=args.adapter_init)
    if args.arch:
        preset.model = {**preset.model, "arch": args.arch}
    summary = train(preset, args.out)
    out = Path(args.out)
    print(f"trained in {summary['train_seconds'] / 60:.1f} min; source validation MAE {summary['val']['mae_mm']:.1f} mm, "
          f"RMSE {summary['val']['rmse_mm']:.1f} mm")
    if not args.no_card:
        model, heads = load_model(out)
        figures = measure(model, FrameBank(preset.val, progress=False), heads)
        command = "proxytta " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[0].endswith("proxytta") \
            else f"proxytta train --preset {args.preset} --out {args.out}"
        print(write_card(out, command, summary, figures, arch_name=type(model).__name__))
    print(f"next: proxytta export --model {out} --height {preset.size[0]} --width {preset.size[1]} "
          f"--out bundles/{out.name}")
    return 0
