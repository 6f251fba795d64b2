"""`proxytta sensitivity`: the paper's (I, z), (I0, z), (I, z0) study on any source."""
from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="model folder (from proxytta train)")
    p.add_argument("--arch", default=None, help="the network the model folder must hold (edgedc, msgchn or "
                   "package.module:Class; default: what its config.json says)")
    p.add_argument("--data", required=True, help="source URI with ground truth, e.g. tum:PATH?size=240x320")
    p.add_argument("--json", action="store_true", help="print the table as one JSON object on the last line")


def run(args: argparse.Namespace) -> int:
    from .card import sensitivity
    from .model import load_model
    from .train import FrameBank

    model, _ = load_model(args.model, args.arch)
    res = sensitivity(model, FrameBank([args.data], progress=True))
    print(f"{'input':<8} {'MAE mm':>9} {'RMSE mm':>9} {'iMAE':>8} {'iRMSE':>8}")
    for name, m in res.items():
        print(f"{name:<8} {m['mae_mm']:>9.1f} {m['rmse_mm']:>9.1f} {m['imae_1km']:>8.2f} {m['irmse_1km']:>8.2f}")
    if args.json:
        print(json.dumps(res))
    return 0
