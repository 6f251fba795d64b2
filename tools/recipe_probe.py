"""Short stage-0 runs of a training preset with one recipe change each, scored where the preset is meant to pay:
MAE with the real image and with the null image on each source-validation part and on the real targets, beside
nearest fill. How docs/PRETRAINED.md's recipe table was measured (minutes a run, not the preset's full stages).

    python tools/recipe_probe.py --preset mobilenet-dc --steps 1500 --loss l1 --extra '{"output": "log"}' \\
        --photometric --misalign 2 --pretrained-lr 5e-5

One JSON line per report (half-way and at the end): steps, minutes, training loss, and per data set `NAME` (I,z)
and `NAME0` (I0,z) in mm; the nearest-fill line comes first. Nothing is written unless --save names a folder.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np
import torch

from proxytta_edge.edge_runtime.layer import init_identity
from proxytta_edge.export.archs import build_network
from proxytta_edge.export.card import TARGETS, baseline_metrics
from proxytta_edge.export.losses import SUPERVISED_LOSSES
from proxytta_edge.export.model import ModelConfig, save_model
from proxytta_edge.export.train import FrameBank, evaluate, get_preset, stage0_parameters, supervised_step_loss
from proxytta_edge.export.train_augment import SparseAugment

SHORT = {"TUM fr1/desk": "desk", "TUM fr1/rpy (late)": "rpy", "NYU v2 (3 test frames)": "nyu"}


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="mobilenet-dc", help="the preset whose data, network and rates start the run")
    p.add_argument("--steps", type=int, default=1500, help="stage-0 steps (cosine schedule over them)")
    p.add_argument("--lr", type=float, default=None, help="the new layers' rate (default: the preset's stage 0)")
    p.add_argument("--pretrained-lr", type=float, default=None, help="the pretrained layers' rate (default: the preset's)")
    p.add_argument("--loss", choices=SUPERVISED_LOSSES, default=None, help="supervised loss (default: the preset's)")
    p.add_argument("--extra", default=None, help="JSON merged into the network's `extra` options, e.g. "
                   "'{\"output\": \"log\"}' or '{\"encoder\": \"deeplabv3_mobilenet_v2_coco_voc\"}'")
    p.add_argument("--width", type=int, default=None, help="the adaptation layer's channels (default: the preset's)")
    p.add_argument("--photometric", action=argparse.BooleanOptionalAction, default=None,
                   help="photometric augmentation of the colour image (default: the preset's)")
    p.add_argument("--misalign", type=float, default=None, help="colour shifted up to this many px against depth, "
                   "a third motion-blurred (default: the preset's)")
    p.add_argument("--every", type=int, default=3, help="score every Nth frame of the long streams (rpy_late)")
    p.add_argument("--targets", default=None, help="NAME=URI,... instead of the card's real targets")
    p.add_argument("--save", default=None, help="write the stage-0 network here (safetensors + config)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    a = parse(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    pre = get_preset(a.preset, pretrained_lr=a.pretrained_lr, loss=a.loss, photometric=a.photometric,
                     misalign=a.misalign, seed=a.seed)
    sparse_aug = SparseAugment() if pre.augment else None  # as train() draws the preset's sparse input
    model_opts = dict(pre.model)
    if a.extra:
        model_opts["extra"] = {**model_opts.get("extra", {}), **json.loads(a.extra)}
    if a.width:
        model_opts["width"] = a.width
    lr = a.lr or pre.stage0.lr
    cache = "runs/recipe_probe_frames"
    train = FrameBank(pre.train, progress=False, cache_dir=cache)
    targets = dict(kv.split("=", 1) for kv in a.targets.split(",")) if a.targets else \
        {SHORT[k]: v for k, v in TARGETS.items()}
    banks = {f"val{i}": FrameBank([u], False, cache_dir=cache) for i, u in enumerate(pre.val)}
    for name, uri in targets.items():
        b = banks[name] = FrameBank([uri], False, cache_dir=cache)
        if len(b) > 50:  # the long stream: every Nth frame
            b.rgb, b.sparse, b.gt = b.rgb[::a.every], b.sparse[::a.every], b.gt[::a.every]
    model = build_network(ModelConfig(profile=pre.profile, **model_opts), where=f"preset {pre.name}")
    if pre.pretrained_lr > 0:
        model.load_pretrained()
    adapter, model.adapter = model.adapter, torch.nn.Identity()  # stage 0: m_φ bypassed
    print(json.dumps({"nearest_fill": {k: round(baseline_metrics(b, model.profile)["mae_mm"], 1) for k, b in banks.items()}}), flush=True)
    opt = torch.optim.Adam(stage0_parameters(model, pre), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, a.steps) / a.steps)))
    t0, losses = time.time(), []
    model.train()
    for step in range(1, a.steps + 1):
        loss = supervised_step_loss(model, train, pre, 0, step, sparse_aug)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if step == a.steps or step == a.steps // 2:
            row = {"step": step, "minutes": round((time.time() - t0) / 60, 1), "loss": round(float(np.mean(losses[-50:])), 4)}
            for k, b in banks.items():
                row[k] = round(evaluate(model, b)["mae_mm"], 1)
                row[k + "0"] = round(evaluate(model, b, image="null")["mae_mm"], 1)
            print(json.dumps(row), flush=True)
    if a.save:  # with m_φ as the identity: the network as stage a would start it
        model.adapter = adapter
        init_identity(model.adapter)
        save_model(model.eval(), None, a.save)
    return 0


if __name__ == "__main__":
    sys.exit(main())
