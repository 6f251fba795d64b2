"""How well each source's colour edges fall on its depth edges (adapters.readers.sevenscenes.edge_agreement), the
mean over its frames: the check behind 7-Scenes' `?register=1`.

    python tools/edge_agreement.py "7scenes:../shared/data/real/sevenscenes_redkitchen?frames=5:500:25&size=240x320" \
        "7scenes:../shared/data/real/sevenscenes_redkitchen?frames=5:500:25&size=240x320&register=1"
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from proxytta_edge.adapters import open_source  # noqa: E402
from proxytta_edge.adapters.readers.sevenscenes import edge_agreement  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("uris", nargs="+", help="frame source URIs with ground-truth depth")
    args = p.parse_args()
    for uri in args.uris:
        scores = [edge_agreement(f.rgb, f.gt) for f in open_source(uri) if f.gt is not None]
        print(f"{np.mean(scores):.3f}  ({len(scores)} frames)  {uri}")


if __name__ == "__main__":
    main()
