"""Stage b alone: new proxy heads for a trained model folder (its backbone and m_φ kept), trained on the
preset's source frames with the preset's stage-b settings (or --steps/--epochs/--lr/--batch), resumable (run the
same command again). Writes OUT/proxy_heads.safetensors, OUT/config.json (the heads' width) and
OUT/heads_summary.json with ℓproxy of the learned and the trivial proxy on the source validation frames.

    python tools/retrain_heads.py --model models/mobilenet-dc --preset mobilenet-dc --out runs/heads \\
        --epochs 8 --steps 250 --hidden 512

Copy the two files into the model folder when the learned proxy is clearly below the trivial one.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from proxytta_edge.export.model import load_model
from proxytta_edge.export.heads_retrain import train_heads, train_heads_cached
from proxytta_edge.export.proxy_train import bank_frames, proxy_figures
from proxytta_edge.export.train import FrameBank, StageConfig, get_preset


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="trained model folder (config.json, model.safetensors)")
    p.add_argument("--preset", default="mobilenet-dc", help="training preset: source frames, crops, augmentation")
    p.add_argument("--out", required=True, help="folder for the heads, their checkpoints and the summary")
    p.add_argument("--epochs", type=int, default=None, help="stage-b epochs (a checkpoint after each)")
    p.add_argument("--steps", type=int, default=None, help="steps per epoch")
    p.add_argument("--lr", type=float, default=None, help="stage-b learning rate")
    p.add_argument("--batch", type=int, default=None, help="batch size")
    p.add_argument("--hidden", type=int, default=None, help="heads' hidden width (default: the model's config)")
    p.add_argument("--cached", type=int, default=0, help="> 0: train on cached features of this many augmented "
                   "frames (export/proxy_train.feature_cache; much faster), else on encoded crops every step")
    p.add_argument("--cache", default=None, help="folder of the cached features (default OUT/checkpoints/features; "
                   "runs of other widths can share one)")
    p.add_argument("--vectors", type=int, default=2048, help="pixel vectors a step with --cached")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--val", action="append", default=None, help="validation URI (repeatable; default: the preset's)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    from proxytta_edge.adapters.atomic import atomic_write_text
    from proxytta_edge.export.model import save_model

    a = parse(argv)
    torch.set_num_threads(a.threads)
    preset = get_preset(a.preset)
    b = preset.stage_b
    preset = replace(preset, batch=a.batch or preset.batch,
                     stage_b=StageConfig(a.epochs or b.epochs, a.steps or b.steps_per_epoch, a.lr or b.lr))
    if a.val:
        preset = replace(preset, val=a.val)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    model, old_heads = load_model(a.model)
    cache = out / "checkpoints" / "frames"
    train_bank = FrameBank(preset.train, cache_dir=cache)
    val_bank = FrameBank(preset.val, cache_dir=cache)
    before = proxy_figures(model, old_heads, bank_frames(val_bank)) if old_heads is not None else None
    t0 = time.time()

    def log(row: dict) -> None:
        print(json.dumps(row), flush=True)
        with open(out / "train_log.jsonl", "a") as fh:
            fh.write(json.dumps(row) + "\n")

    if a.cached > 0:
        heads, ema = train_heads_cached(model, preset, out, train_bank, val_bank, a.hidden, a.cached,
                                        vectors=a.vectors, cache=a.cache, log=log)
    else:
        heads, ema = train_heads(model, preset, out, train_bank, val_bank, a.hidden, log)
    if a.hidden:
        model.cfg = replace(model.cfg, proxy_hidden=a.hidden)
    after = proxy_figures(model, heads, bank_frames(val_bank))
    save_model(model, heads, out)
    (out / "model.safetensors").unlink()  # the backbone is the model folder's, unchanged
    summary = {"model": a.model, "preset": a.preset, "stage_b": vars(preset.stage_b), "batch": preset.batch,
               "hidden": heads.projector[0].out_features, "val": preset.val, "val_frames": len(val_bank),
               "train_frames": len(train_bank), "proxy_val_before": before, "proxy_val": after, "target_ema": ema,
               "wall_seconds_this_run": round(time.time() - t0, 1)}
    atomic_write_text(out / "heads_summary.json", json.dumps(summary, indent=2))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
