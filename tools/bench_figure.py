"""The `proxytta bench` table as a picture: per method and mode, each side's frame time (bar: median, tick: mean,
whisker: p95) and the runtime's stages (docs/PERFORMANCE.md).

    proxytta bench --data "tum:../shared/data/real/tum_fr1_desk" --methods none,proxytta-fast \\
        --modes adapt-then-predict --threads 1 --json | tail -n 1 > bench.json
    python tools/bench_figure.py bench.json --out docs/img/bench.png
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

SIDES = ("reference", "compiled", "runtime")
COLOURS = {"reference": "#9e9e9e", "compiled": "#6d8fb3", "runtime": "#2e7d32", "monitored": "#a5d6a7"}


def draw(result: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["methods"]
    fig, (ax, st) = plt.subplots(1, 2, figsize=(10, 3.2), gridspec_kw={"width_ratios": [3, 2]})
    width = 0.2
    for i, (key, e) in enumerate(rows.items()):
        sides = [s for s in SIDES if s in e] + (["monitored"] if e.get("monitor") else [])
        for j, side in enumerate(sides):
            t = e["monitor"]["frame_ms"] if side == "monitored" else e[side]["total_ms"]
            x = i + (j - (len(sides) - 1) / 2) * width
            ax.bar(x, t["median"], width, color=COLOURS[side], label=side if i == 0 or side == "monitored" else None)
            ax.plot([x - width / 3, x + width / 3], [t["mean"]] * 2, color="black", lw=1)
            ax.plot([x, x], [t["median"], t["p95"]], color="black", lw=0.6)
    ax.set_xticks(range(len(rows)), [k.replace("/", "\n") for k in rows], fontsize=8)
    ax.set_ylabel("ms per frame")
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles))
    ax.legend(uniq.values(), uniq.keys(), fontsize=8, frameon=False)
    ax.set_title(f"speed-up {result['speedup']:.2f}× ({result['headline']}), {result['threads']} thread(s)",
                 fontsize=9)
    stages = [s for s in next(iter(rows.values()))["runtime"]["stages_ms"]]
    left = [0.0] * len(rows)
    for s in stages:
        vals = [e["runtime"]["stages_ms"].get(s, 0.0) for e in rows.values()]
        st.barh(range(len(rows)), vals, left=left, label=s)
        left = [a + b for a, b in zip(left, vals)]
    st.set_yticks(range(len(rows)), list(rows), fontsize=8)
    st.set_xlabel("runtime stages, median ms")
    st.legend(fontsize=7, frameon=False, loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python tools/bench_figure.py", description=__doc__.splitlines()[0])
    p.add_argument("json", help="the last line of `proxytta bench --json` (a file, or - for stdin)")
    p.add_argument("--out", required=True, help="PNG to write")
    args = p.parse_args(argv)
    text = sys.stdin.read() if args.json == "-" else Path(args.json).read_text()
    try:
        result = json.loads(text.strip().splitlines()[-1])
        result["methods"]
    except (ValueError, IndexError, KeyError, TypeError):
        p.error(f"{args.json}: not the JSON line of `proxytta bench --json`")
    draw(result, Path(args.out))
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
