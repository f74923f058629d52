"""Training on two processes (torchrun, DistributedDataParallel over gloo on 127.0.0.1) gives
the weights of the single-process run with the same global batch and seed."""

from __future__ import annotations

import os
import subprocess
import sys

import torch
from conftest import ROOT, free_port

ARGS = ["--preset", "tiny", "--batch-size", "8", "--val-size", "8", "--pool-size", "16",
        "--seed", "4", "--threads", "1", "--no-progress", "--lr", "3e-3", "--warmup", "1"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo",
       "MASTER_ADDR": "127.0.0.1"}


def train(out, iters: int, processes: int = 1) -> dict:
    cmd = [sys.executable, "-m", "training.train", *ARGS, "--iters", str(iters),
           "--val-every", str(iters), "--out", str(out)]
    if processes > 1:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1",
               "--nproc-per-node", str(processes), "--master-addr", "127.0.0.1",
               "--master-port", str(free_port()), "-m", *cmd[2:]]
    proc = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return torch.load(out / "ckpt.pt", map_location="cpu", weights_only=False)


def test_two_processes_train_what_one_does(tmp_path):
    one = train(tmp_path / "one", 4)
    two = train(tmp_path / "two", 4, processes=2)
    shorter = train(tmp_path / "three", 3)
    assert one["iter"] == two["iter"] == 4 and two["history"][-1]["iter"] == 4
    assert one["gen"].equal(two["gen"])  # the same stream of batches was drawn
    worst = gap_to_shorter = 0.0
    for name, w in one["model"].items():
        worst = max(worst, float((w - two["model"][name]).abs().max()))
        gap_to_shorter = max(gap_to_shorter, float((w - shorter["model"][name]).abs().max()))
    # equal up to the order of the gradient sums; one more step moves the weights far more
    assert worst < 1e-5, worst
    assert gap_to_shorter > 100 * max(worst, 1e-7), (gap_to_shorter, worst)
    assert (tmp_path / "two" / "meta_filter.pt").is_file()
