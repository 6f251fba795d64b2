"""How well each source's colour edges fall on its depth edges (adapters.readers.sevenscenes.edge_agreement), the
mean over its frames: the check behind 7-Scenes' `?register=1`.

    python tools/edge_agreement.py "7scenes:../shared/data/real/sevenscenes_redkitchen?frames=5:500:25&size=240x320" \
        "7scenes:../shared/data/real/sevenscenes_redkitchen?frames=5:500:25&size=240x320&register=1"
"""
from __future__ import annotations

import argparse
import sys

import numpy as np


from proxytta_edge.adapters import open_source
from proxytta_edge.adapters.readers.sevenscenes import edge_agreement


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python tools/edge_agreement.py", description=__doc__.splitlines()[0])
    p.add_argument("uris", nargs="+", help="frame source URIs with ground-truth depth")
    args = p.parse_args(argv)
    for uri in args.uris:
        with open_source(uri) as src:
            scores = [edge_agreement(f.rgb, f.gt) for f in src if f.gt is not None]
        if not scores:
            p.error(f"{uri}: no frame with ground-truth depth")
        print(f"{np.mean(scores):.3f}  ({len(scores)} frames)  {uri}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
