"""Training throughput (samples/s) in one run: 1 and 2 processes (torchrun, gloo on the CPU / nccl on GPUs) and
0, 1, 2 DataLoader workers, on the same config, from each run's train_log.jsonl (the last epoch, so that start-up
is left out). Also the time per step of a config, for the estimate of a long run (docs/TRAINING.md).

    python tools/train_throughput.py --settings 1x0 1x1 1x2 2x0 --size 96x128 --steps 20
    python tools/train_throughput.py --settings 1x2 --size 480x640 --crop 256x320 --width 32 --device cuda
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

CONFIG = """
name = "throughput-probe"
size = [{h}, {w}]
crop = {crop}
train = ["synthetic:indoor?frames={frames}&seed=1&size={h}x{w}&sparse=uniform:0.005"]
val = ["synthetic:indoor?frames=2&seed=99&size={h}x{w}&sparse=uniform:0.005"]
batch = {batch}
stages = ["0"]
sampling = "per-sample"
augment = {augment}
[stage0]
epochs = 2
steps_per_epoch = {steps}
[model]
width = {width}
"""


def run_setting(cfg: Path, out: Path, procs: int, workers: int, device: str, loader: str, threads: int) -> dict:
    train = ["-m", "proxytta_edge.cli", "train", "--config", str(cfg), "--out", str(out), "--no-card",
             "--workers", str(workers), "--device", device, "--loader", loader, "--threads", str(threads)]
    cmd = [sys.executable, *train] if procs == 1 else \
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(procs), *train]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
    rows = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    last = rows[-1]
    summary = json.loads((out / "train_summary.json").read_text())
    return {"processes": procs, "workers": workers, "samples_per_s": last["samples_per_s"],
            "s_per_step": round(last["seconds"] / summary["preset"]["stage0"]["steps_per_epoch"], 4),
            "device": summary["device_name"], "loader": summary["loader"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--settings", nargs="+", default=["1x0", "1x1", "1x2", "2x0"],
                    help="PROCESSESxWORKERS[:memory|stream], each a run of the same config (loader: --loader)")
    ap.add_argument("--size", default="96x128")
    ap.add_argument("--crop", default="none", help="HxW or none")
    ap.add_argument("--frames", type=int, default=16, help="synthetic frames in the training set")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--width", type=int, default=16)
    ap.add_argument("--steps", type=int, default=20, help="steps per epoch (2 epochs; the second is timed)")
    ap.add_argument("--augment", action="store_true", help="per-sample sparse patterns + photometric (loader work)")
    ap.add_argument("--loader", default="stream", choices=("stream", "memory"))
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    ap.add_argument("--scratch", default=None)
    a = ap.parse_args(argv)
    h, w = (int(x) for x in a.size.split("x"))
    crop = "false" if a.crop == "none" else "[" + ", ".join(a.crop.split("x")) + "]"
    scratch = Path(a.scratch or tempfile.mkdtemp(prefix="train_throughput_"))
    cfg = scratch / "c.toml"
    cfg.write_text(CONFIG.format(h=h, w=w, crop=crop, frames=a.frames, batch=a.batch, steps=a.steps,
                                 width=a.width, augment="true" if a.augment else "false"))
    rows = []
    for s in a.settings:
        shape, _, loader = s.partition(":")
        procs, workers = (int(x) for x in shape.split("x"))
        out = scratch / f"run_{shape}_{loader or a.loader}"
        subprocess.run(["rm", "-rf", str(out)], check=True)
        rows.append(run_setting(cfg, out, procs, workers, a.device, loader or a.loader, a.threads))
        print(json.dumps(rows[-1]), flush=True)
    base = rows[0]["samples_per_s"]
    print(f"\n{a.size}, crop {a.crop}, batch {a.batch}, width {a.width}, augment {a.augment}\n")
    print("| processes | loader workers | loader | samples/s | s/step | × first row | device |\n"
          "|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['processes']} | {r['workers']} | {r['loader']} | {r['samples_per_s']} | {r['s_per_step']} | "
              f"{r['samples_per_s'] / base:.2f} | {r['device']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
