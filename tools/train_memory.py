"""Training memory against the data's size: `folder:` recordings of N frames on disk (a few distinct synthetic
frames written again and again), and the peak RSS of `proxytta train --config` on each (the trainer and its
DataLoader workers summed), for the streaming loader and the in-memory bank.

    python tools/train_memory.py --frames 500 5000 --loaders stream memory --workers 2
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

CONFIG = """
name = "memory-probe"
size = [{h}, {w}]
crop = false
train = ["folder:{rec}"]
val = ["synthetic:indoor?frames=2&seed=99&size={h}x{w}&sparse=uniform:0.02"]
batch = 8
stages = ["0"]
[stage0]
epochs = 1
steps_per_epoch = {steps}
[model]
width = 8
proxy_hidden = 16
proxy_out = 16
"""


def write_recording(path: Path, frames: int, h: int, w: int, distinct: int = 20) -> None:
    from proxytta_edge.adapters import open_source
    from proxytta_edge.adapters.recording import RecordingWriter

    src = open_source(f"synthetic:indoor?frames={distinct}&seed=1&size={h}x{w}&sparse=uniform:0.02")
    base = [src[i] for i in range(distinct)]
    with RecordingWriter(path, sensor_meta={"from": "tools/train_memory.py"}) as rec:
        for n in range(frames):
            rec.write(replace(base[n % distinct], t=n / 30.0, index=n))


def tree_rss_mb(pid: int) -> float:
    """RSS of a process and all its descendants (MiB), from /proc."""
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d))
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        todo += children.get(p, [])
        try:
            for line in open(f"/proc/{p}/status"):
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            pass
    return total / 1024


def peak_rss(cmd: list[str]) -> tuple[float, float]:
    t0 = time.time()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak = 0.0
    while proc.poll() is None:
        peak = max(peak, tree_rss_mb(proc.pid))
        time.sleep(0.05)
    if proc.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{proc.stderr.read()[-2000:]}")
    return peak, time.time() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[500, 5000])
    ap.add_argument("--loaders", nargs="+", default=["stream", "memory"], choices=("stream", "memory"))
    ap.add_argument("--size", default="96x128", help="HxW of the recorded frames")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scratch", default=None, help="folder for the recordings (default: a temporary one)")
    a = ap.parse_args(argv)
    h, w = (int(x) for x in a.size.split("x"))
    scratch = Path(a.scratch or tempfile.mkdtemp(prefix="train_memory_"))
    rows = []
    for n in a.frames:
        rec = scratch / f"rec{n}"
        if not (rec / "index.jsonl").is_file():
            write_recording(rec, n, h, w)
        cfg = scratch / f"c{n}.toml"
        cfg.write_text(CONFIG.format(h=h, w=w, rec=rec, steps=a.steps))
        for loader in a.loaders:
            out = scratch / f"m{n}_{loader}"
            cmd = [sys.executable, "-m", "proxytta_edge.cli", "train", "--config", str(cfg), "--out", str(out),
                   "--no-card", "--threads", "1", "--loader", loader, "--workers", str(a.workers)]
            subprocess.run(["rm", "-rf", str(out)], check=True)
            peak, secs = peak_rss(cmd)
            rows.append({"frames": n, "loader": loader, "workers": a.workers, "peak_rss_mb": round(peak, 1),
                         "seconds": round(secs, 1)})
            print(json.dumps(rows[-1]), flush=True)
    print("\n| frames on disk | loader | workers | peak RSS (MiB, trainer + workers) | wall s |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['frames']} | {r['loader']} | {r['workers']} | {r['peak_rss_mb']} | {r['seconds']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
