"""`proxytta export --model DIR --height H --width W --out bundles/NAME [--variant fast|full|both] [--fp16]
[--int8 --calib URI] [--opset N] [--parity URI] [--presets-from BUNDLE|FILE]`: write a bundle (docs/BUNDLE.md)
and check it."""
from __future__ import annotations

import argparse
import sys

# = 100 × reduced_precision.DEFAULT_MAX_REL_CHANGE; not imported from there: the CLI imports every command module
# when it builds its parser, and reduced_precision imports torch
MAX_ACCURACY_LOSS_PCT = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="model folder (config.json, model.safetensors, proxy_heads)")
    parser.add_argument("--arch", default=None, help="the network the model folder must hold (edgedc, msgchn or "
                        "package.module:Class; default: what its config.json says)")
    parser.add_argument("--height", type=int, required=True, help="input height (a multiple of 16)")
    parser.add_argument("--width", type=int, required=True, help="input width (a multiple of 16)")
    parser.add_argument("--out", required=True, help="bundle folder to write, e.g. bundles/default")
    parser.add_argument("--variant", choices=("fast", "full", "both"), default="both",
                        help="fast: adaptation layer only (BN eval); full: + decoder BN affine with batch "
                             "statistics (default: both)")
    parser.add_argument("--fp16", action="store_true", help="also write predict_fp16.onnx and measure its MAE")
    parser.add_argument("--int8", action="store_true", help="also write predict_int8.onnx (needs --calib)")
    parser.add_argument("--calib", metavar="URI", help="frames for int8 calibration, e.g. synthetic:indoor?frames=16")
    parser.add_argument("--max-accuracy-loss", type=float, default=MAX_ACCURACY_LOSS_PCT, metavar="PCT",
                        help="write an fp16/int8 graph only if its MAE on the parity frames' ground truth is at most "
                             "this many percent above float32 (default %(default)g)")
    parser.add_argument("--opset", type=int, help="ONNX opset (default 18: onnxruntime's opset-18 AveragePool kernel is much faster on CPU)")
    parser.add_argument("--parity", metavar="URI", help="frames for the parity figures and reduced-precision MAE "
                                                       "(default: TUM fr1/desk from ../shared/data/real, else synthetic)")
    parser.add_argument("--parity-frames", type=int, default=2,
                        help="frames whose inputs and torch outputs parity.safetensors keeps (about 3 MB each at "
                             "240x320; default 2)")
    parser.add_argument("--presets-from", metavar="BUNDLE|FILE", help="the method presets: those of this bundle, "
                        "exported from the same weights (checked), or of this preset file (proxytta tune --presets); "
                        "default: those of the bundle at --out when it was exported from the same weights, else the "
                        "kit's built-in ones (export then says which presets no sweep chose)")
    parser.add_argument("--force", action="store_true", help="put the bundle at --out even if its checks fail "
                        "(default: a failing bundle is kept beside it as OUT.failed and --out is left as it was)")
    parser.add_argument("--quiet", action="store_true", help="no progress display")


def run(args: argparse.Namespace) -> int:
    from proxytta_edge.adapters.errors import KitError
    from proxytta_edge.edge_runtime.verify import format_table

    from .bundle_writer import export_bundle
    from .model import load_model

    if args.int8 and not args.calib:
        raise KitError("--int8 needs --calib URI (frames to calibrate the activation ranges on)")
    if args.calib and not args.int8:
        raise KitError("--calib is only used with --int8")
    model, heads = load_model(args.model, args.arch)
    variants = ("fast", "full") if args.variant == "both" else (args.variant,)
    result = export_bundle(model, heads, args.height, args.width, args.out, variants=variants, fp16=args.fp16,
                           int8_calib=args.calib if args.int8 else None, opset=args.opset, parity_uri=args.parity,
                           parity_frames=args.parity_frames, progress=not args.quiet,
                           max_rel_change=args.max_accuracy_loss / 100, presets_from=args.presets_from,
                           force=args.force)
    m = result.manifest
    sizes = ", ".join(f"{name} {g['size_bytes'] / 1e6:.2f} MB" for name, g in m["graphs"].items())
    print(f"wrote {result.path} in {result.seconds:.0f} s: {sizes}")
    for kind, f in m["reduced_precision"].items():
        if f["mae_mm"] is None:
            print(f"{kind}: no ground truth in {f['data']}, accuracy not measured")
        else:
            limit = f"; threshold {100 * f['threshold']:.2f} %" if "threshold" in f else ""
            print(f"{kind}: MAE {f['mae_mm']:.1f} mm vs fp32 {f['mae_mm_fp32']:.1f} mm ({100 * f['rel_change']:+.2f} %"
                  f"{limit})")
    refused = [f["refused"] for f in m["reduced_precision"].values() if f.get("refused")]
    for why in refused:
        print(f"proxytta export: refused {why}", file=sys.stderr)
    print(format_table(result.checks))
    if result.presets_note:
        print(result.presets_note)
    _warn_untuned(result.path)
    if refused:
        return 1
    if not result.ok:
        failed = [c.name for c in result.checks if not c.ok]
        where = (f"written to {result.path} (--force)" if args.force else
                 f"kept at {result.path}; {args.out} is as it was (--force puts a failing bundle there)")
        print(f"proxytta export: the bundle failed its checks ({'; '.join(failed)}); {where}", file=sys.stderr)
        return 1
    print(f"next:\n  proxytta verify {result.path}\n  proxytta info {result.path}\n  proxytta replay --bundle {result.path}")
    return 0


def _warn_untuned(path) -> None:
    """Loudly, on stderr: the presets of the written bundle that no sweep chose."""
    from proxytta_edge.edge_runtime.bundle import load_bundle, untuned_note

    note = untuned_note(load_bundle(path, check_hashes=False))
    if note:
        print(f"proxytta export: warning: {note}", file=sys.stderr)
