"""`proxytta info BUNDLE`: graphs, sizes, inputs/outputs by role, presets, parity and reduced-precision figures."""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", help="bundle folder (written by `proxytta export`)")
    parser.add_argument("--json", action="store_true", help="print the manifest (without file hashes) as JSON")


def run(args: argparse.Namespace) -> int:
    import json

    from .bundle import load_bundle, untuned_presets, untuned_note
    from .verify import info_json, info_text

    bundle = load_bundle(args.bundle)
    if args.json:
        doc = json.loads(info_json(bundle))
        doc["presets_untuned"] = untuned_presets(bundle)
        print(json.dumps(doc, indent=2))
        return 0
    print(info_text(bundle))
    note = untuned_note(bundle)
    if note:
        print(f"\n{note}")
    return 0
