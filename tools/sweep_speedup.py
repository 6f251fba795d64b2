"""Measure a local sweep against sequential `proxytta replay` runs of the same cells, in one run, back to back
(the figures of docs/SWEEPS.md):

    python tools/sweep_speedup.py --data URI --methods lz-lsm,proxytta-fast --lr 1e-4,2e-4 --trials 2 --frames 15

Sequential: one `proxytta replay` process per (method, setting) covering every trial, on all cores (what a bash
loop over settings does). Sweep: one `proxytta sweep` process into a fresh folder, a local Ray instance on
`--num-cpus` cores, one thread per cell. Then Ray's own cost: start-up, and the round trip of an empty task."""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _timed(cmd: list[str]) -> tuple[float, dict]:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd[2:5])}... failed: {proc.stderr.strip()[-500:]}")
    return time.perf_counter() - t0, json.loads(proc.stdout.strip().splitlines()[-1])


def ray_overhead(num_cpus: int, n: int = 100) -> dict[str, float]:
    import ray

    from proxytta_edge.sweeps.runner import connect

    t0 = time.perf_counter()
    connect(None, num_cpus)
    init_s = time.perf_counter() - t0

    @ray.remote(num_cpus=1)
    def noop(x: int) -> int:
        return x

    ray.get([noop.remote(i) for i in range(num_cpus)])  # workers started
    t0 = time.perf_counter()
    for i in range(n):
        ray.get(noop.remote(i))
    per_task_ms = (time.perf_counter() - t0) / n * 1000
    ray.shutdown()
    return {"ray_init_s": init_s, "task_round_trip_ms": per_task_ms}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python tools/sweep_speedup.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", default=None)
    p.add_argument("--data", required=True)
    p.add_argument("--methods", default="lz-lsm,proxytta-fast")
    p.add_argument("--lr", default="1e-4,2e-4")
    p.add_argument("--trials", type=int, default=2)
    p.add_argument("--frames", type=int, default=15)
    p.add_argument("--num-cpus", type=int, default=2)
    args = p.parse_args(argv)
    common = ["--data", args.data, "--trials", str(args.trials), "--frames", str(args.frames), "--quiet", "--json"]
    if args.bundle:
        common += ["--bundle", args.bundle]
    cli = [sys.executable, "-m", "proxytta_edge.cli"]
    seq_s, seq = 0.0, {}
    for method in args.methods.split(","):
        for lr in args.lr.split(","):
            s, res = _timed([*cli, "replay", "--methods", method, "--lr", lr, *common])
            seq_s += s
            seq[(method, float(lr))] = res["methods"][method]["mae_mm"]["mean"]
    print(f"sequential replays: {seq_s:.1f} s", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        sweep_s, res = _timed([*cli, "sweep", "--methods", args.methods, "--lr", args.lr, "--out", str(Path(tmp) / "sw"),
                               "--num-cpus", str(args.num_cpus), "--threads", "1", *common])
        cell_s = [json.loads(f.read_text())["result"]["wall_s"] for f in (Path(tmp) / "sw" / "cells").glob("*.json")]
    swept = {(m, r["setting"]["lr"]): e["mae_mm"]["mean"] for r in res["results"] for m, e in r["methods"].items()}
    rel = max(abs(swept[k] - v) / v for k, v in seq.items())
    print(f"cells: {res['cells']['total']} ({args.methods} × lr {args.lr} × {args.trials} trials, {args.frames} frames)")
    print(f"sequential replays: {seq_s:.1f} s; sweep: {sweep_s:.1f} s; speed-up {seq_s / sweep_s:.2f}×")
    print(f"sweep cells: in-task time {sum(cell_s):.1f} s in total, {sum(cell_s) / len(cell_s):.2f} s per cell",
          flush=True)
    over = ray_overhead(args.num_cpus)
    print(f"Ray: start-up {over['ray_init_s']:.1f} s, empty-task round trip {over['task_round_trip_ms']:.2f} ms")
    print(f"MAE, sweep vs sequential (2 threads vs 1 per cell): max relative difference {rel:.2e}")
    print(json.dumps({"sequential_s": seq_s, "sweep_s": sweep_s, "speedup": seq_s / sweep_s, "cell_s": cell_s,
                      "mae_max_rel_diff": rel, **over}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
