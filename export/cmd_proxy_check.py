"""`proxytta proxy-check`: are a model's proxy heads fit for adaptation (export/proxy_check.py)?"""
from __future__ import annotations

import argparse
import json

# colour, tone, resolution and geometry shifts of another camera, and fog (a defined constant here: `--help` must
# not import torch)
DEFAULT_SHIFTS = ("white_balance:3", "color_response:3", "gamma:3", "low_res:3", "misregistration:3", "fog:3")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="model folder with proxy_heads.safetensors")
    p.add_argument("--data", required=True, help="source URI with ground truth, e.g. tum:PATH?frames=0:20&size=240x320")
    p.add_argument("--shifts", default=",".join(DEFAULT_SHIFTS),
                   help="image shifts NAME:SEV, comma-separated (any --corruptions name; default: %(default)s)")
    p.add_argument("--method", default="proxytta-fast", help="the method whose weights the gradient ratio uses")
    p.add_argument("--bundle", default=None, help="read the method's weights from this bundle's presets "
                   "(default: the kit's presets for the model's profile)")
    p.add_argument("--w-proxy", type=float, default=None, help="override the method's w_proxy")
    p.add_argument("--grad-frames", type=int, default=8, help="frames of --data for the gradient ratio")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object on the last line")


def _method(args: argparse.Namespace, profile: str):
    from proxytta_edge.edge_runtime.methods import get_method, methods_from_manifest

    table = None
    if args.bundle:
        from proxytta_edge.edge_runtime.bundle import load_bundle

        table = methods_from_manifest(load_bundle(args.bundle, check_hashes=False).presets, profile)
    spec = get_method(args.method, profile, table)
    return spec.with_overrides(w_proxy=args.w_proxy) if args.w_proxy is not None else spec


def run(args: argparse.Namespace) -> int:
    from proxytta_edge.adapters.corruptions import Corruption
    from proxytta_edge.adapters.errors import KitError

    from .model import load_model
    from .proxy_check import gradient_ratio, shift_table, verdict

    shifts = [s.strip() for s in args.shifts.split(",") if s.strip()]
    for s in shifts:
        try:
            Corruption.parse(s)
        except ValueError as exc:
            raise KitError(f"--shifts: {exc}") from None
    model, heads = load_model(args.model)
    if heads is None:
        raise KitError(f"{args.model}: no proxy_heads.safetensors (train stage b first)")
    spec = _method(args, model.cfg.profile)
    rows = shift_table(model, heads, args.data, shifts, progress=False)
    from .train import FrameBank

    bank = FrameBank([args.data], progress=False)
    n = max(1, min(args.grad_frames, len(bank)))
    ratio = gradient_ratio(model, heads, list(zip(bank.rgb[:n], bank.sparse[:n])), spec.w_z, spec.w_sm,
                           spec.w_proxy if spec.w_proxy > 0 else 0.4, spec.proxy_cutoff)
    print(f"{'stream':<20} {'MAE mm':>8} {'(I0,z)':>8} {'ℓp learned':>11} {'ℓp trivial':>11} {'gain':>6} "
          f"{'Δℓp':>7} {'ΔMAE':>7}")
    for r in rows:
        print(f"{r['stream']:<20} {r['mae_mm']:>8.1f} {r['mae_null_mm']:>8.1f} {r['learned']:>11.3f} "
              f"{r['trivial']:>11.3f} {100 * r['gain']:>5.0f}% {r['proxy_rise']:>+7.3f} {r['mae_rise_mm']:>+7.1f}")
    lines = verdict(rows, ratio)
    for line in lines:
        print(line)
    if args.json:
        print(json.dumps({"method": spec.name, "rows": rows, "gradient": ratio, "verdict": lines,
                          "fit": not any(x.startswith("NOT FIT") for x in lines)}))
    return 0
