"""torchrun + DistributedDataParallel on the CPU (gloo): two processes with global batch B train what one process
with batch B trains, within a tolerance (each process's BatchNorm normalises over its own B/2 samples, as DDP does
without SyncBatchNorm, which runs on GPUs only); a run killed mid-stage and started again ends with the weights of
an uninterrupted one."""
import json
import os
import signal
import subprocess
import sys
import time

import torch
from safetensors.torch import load_file

CONFIG = """
name = "ddp-check"
size = [48, 64]
crop = false
train = ["synthetic:indoor?frames=16&seed=1&size=48x64&sparse=uniform:0.02"]
val = ["synthetic:indoor?frames=4&seed=99&size=48x64&sparse=uniform:0.02"]
batch = 8
stages = ["0"]
sampling = "per-sample"
[stage0]
epochs = {epochs}
steps_per_epoch = 5
lr = 0.001
[model]
width = 8
proxy_hidden = 32
proxy_out = 32
"""


def torchrun(cfg, out, *extra, wait=True):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "proxytta_edge.cli", "train", "--config", str(cfg), "--out", str(out), "--no-card",
           "--threads", "1", *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if not wait:
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    return res.stdout + res.stderr


def kill_tree(pid):
    """SIGKILL a process and every descendant (torchrun's workers run in their own process groups)."""
    children = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = open(f"/proc/{d}/stat").read()
            except OSError:
                continue
            children.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(d))
    todo, tree = [pid], []
    while todo:
        p = todo.pop()
        tree.append(p)
        todo += children.get(p, [])
    for p in tree:
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass


def rel_diff(a, b):
    keys = [k for k in a if a[k].is_floating_point() and "running" not in k]
    num = sum(float((a[k] - b[k]).pow(2).sum()) for k in keys)
    return (num / sum(float(a[k].pow(2).sum()) for k in keys)) ** 0.5


def log_rows(out):
    return [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]


def test_two_gloo_processes_match_one_process_with_the_same_global_batch(tmp_path):
    from proxytta_edge.export.train import train
    from proxytta_edge.export.train_config import load_config

    cfg = tmp_path / "c.toml"
    cfg.write_text(CONFIG.format(epochs=2))
    torchrun(cfg, tmp_path / "two")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(load_config(cfg)[0], tmp_path / "one", progress=False)
    finally:
        torch.set_num_threads(before)
    one, two = log_rows(tmp_path / "one"), log_rows(tmp_path / "two")
    assert len(one) == len(two) == 2
    summary = json.loads((tmp_path / "two" / "train_summary.json").read_text())
    assert summary["world_size"] == 2 and summary["device"] == "cpu"
    # the stated tolerance (docs/TRAINING.md): losses and validation MAE within 1 %, weights within 10 % relative
    for r1, r2 in zip(one, two):
        assert abs(r2["train_loss"] / r1["train_loss"] - 1) < 0.01, (r1, r2)
        assert abs(r2["val_mae_mm"] / r1["val_mae_mm"] - 1) < 0.01, (r1, r2)
    d = rel_diff(load_file(str(tmp_path / "one" / "model.safetensors")),
                 load_file(str(tmp_path / "two" / "model.safetensors")))
    assert d < 0.10, d


def test_killed_ddp_run_resumes_into_the_uninterrupted_one(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(CONFIG.format(epochs=4))
    torchrun(cfg, tmp_path / "whole")
    proc = torchrun(cfg, tmp_path / "killed", wait=False)
    ckpt = tmp_path / "killed" / "checkpoints" / "0.safetensors"
    deadline = time.time() + 240
    while not ckpt.is_file() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    kill_tree(proc.pid)  # every process of the run, mid-stage
    proc.wait()
    time.sleep(0.5)
    assert ckpt.is_file() and not (tmp_path / "killed" / "model.safetensors").exists()
    done = len(log_rows(tmp_path / "killed"))
    assert 1 <= done < 4
    out = torchrun(cfg, tmp_path / "killed")
    assert "resuming after epoch" in out
    whole = load_file(str(tmp_path / "whole" / "model.safetensors"))
    resumed = load_file(str(tmp_path / "killed" / "model.safetensors"))
    assert whole.keys() == resumed.keys()
    differ = [k for k in whole if not torch.equal(whole[k], resumed[k])]
    assert not differ, differ
    assert [r["train_loss"] for r in log_rows(tmp_path / "whole")] == \
        [r["train_loss"] for r in log_rows(tmp_path / "killed")][:4]
