"""A soak of `proxytta run`: FRAMES frames in RUNS processes, each stopped by SIGTERM (as systemd stops and restarts
the service) and the next resumed from the state file, recording into one folder (a run folder per start).

What it checks and prints as one JSON line: every frame a run received was adapted on and recorded (nothing lost:
`done:` counts, the recording's frames, the state saved at each stop and resumed at each start), and resident memory
is flat: the steady RSS of every run (the median of its status lines after the first fifth of its frames) within
`--rss-tolerance` of the first run's, and within each run the last status line's RSS within it of that median.

    python tools/soak_run.py --bundle BUNDLE [--frames 10000] [--runs 4] [--out DIR]

A small bundle keeps it short, e.g. the default model exported at 48×64:
    proxytta export --model models/default --height 48 --width 64 --variant fast --out /tmp/soak-bundle --quiet
"""
from __future__ import annotations

import argparse
import json
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STATUS = re.compile(r"^\[(\d+) frames\].*\brss (\d+) MB")
DONE = re.compile(r"^done: (\d+) frames")


def one_run(cmd: list[str], frames: int, log: Path) -> dict:
    """Start `proxytta run`, SIGTERM it once `frames` frames were adapted, and read its status lines."""
    with open(log, "w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
    rss: list[tuple[int, int]] = []
    done = None
    t0 = time.monotonic()
    for line in proc.stdout:
        m = STATUS.match(line)
        if m:
            rss.append((int(m.group(1)), int(m.group(2))))
            if rss[-1][0] >= frames and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        m = DONE.match(line)
        if m:
            done = int(m.group(1))
    proc.wait()
    return {"rc": proc.returncode, "done": done, "rss": rss, "wall_s": time.monotonic() - t0,
            "stderr": log.read_text()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("--frames", type=int, default=10000, help="frames in all (default %(default)s)")
    p.add_argument("--runs", type=int, default=4, help="processes: runs - 1 restarts (default %(default)s)")
    p.add_argument("--out", default=None, help="folder for state, recording and logs (default: a temp folder)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rss-tolerance", type=float, default=0.05)
    args = p.parse_args()
    from proxytta_edge.adapters import open_source

    out = Path(args.out or tempfile.mkdtemp(prefix="proxytta-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    state, rec = out / "state.safetensors", out / "rec"
    per_run = args.frames // args.runs
    runs = []
    for k in range(args.runs):
        # a stream longer than the run (each start its own scenes), stopped by SIGTERM after `per_run` frames
        source = f"synthetic:indoor?frames={2 * per_run}&size=48x64&sparse=uniform:0.02&seed={k}"
        cmd = ["proxytta", "run", "--bundle", args.bundle, "--source", source, "--state", str(state),
               "--state-every", "500", "--record", str(rec), "--threads", str(args.threads), "--status-every-s",
               "0.5", "--method", "proxytta-fast"]
        r = one_run(cmd, per_run, out / f"run{k}.log")
        resumed = "state: resumed from" in r["stderr"]
        runs.append({**r, "resumed": resumed, "saved": f"state saved: {state}" in r["stderr"]})
        print(f"run {k}: rc {r['rc']}, {r['done']} frames, {r['wall_s']:.0f} s, resumed {resumed}", file=sys.stderr)
    folders = sorted(rec.iterdir())
    recorded = [len(open_source(f"folder:{f}")) for f in folders]
    steady, drift = [], []
    for r in runs:
        late = [mb for n, mb in r["rss"] if n >= per_run / 5] or [mb for _, mb in r["rss"]]
        steady.append(statistics.median(late))
        drift.append(late[-1] / steady[-1] - 1)
    between = max(abs(s / steady[0] - 1) for s in steady)
    report = {"frames": sum(r["done"] or 0 for r in runs), "runs": len(runs), "restarts": len(runs) - 1,
              "rc": [r["rc"] for r in runs], "done": [r["done"] for r in runs], "recorded": recorded,
              "resumed": [r["resumed"] for r in runs], "saved": [r["saved"] for r in runs],
              "steady_rss_mb": steady, "rss_between_runs": between, "rss_drift_in_run": drift,
              "wall_s": sum(r["wall_s"] for r in runs), "out": str(out)}
    ok = (all(rc == 0 for rc in report["rc"]) and recorded == report["done"] and all(report["saved"])
          and report["resumed"] == [False] + [True] * (len(runs) - 1) and report["frames"] >= args.frames
          and between <= args.rss_tolerance and max(abs(d) for d in drift) <= args.rss_tolerance)
    report["ok"] = ok
    print(json.dumps(report))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
