"""Per-step latency of the EKF backends, printed as JSON (ms per ``step`` call).

Streams one seeded SPEC instance through ``EKF`` (casadi and filterpy engines) and
``AugmentedEKF`` (casadi engine), timing each ``step`` call (input validation included)
with ``time.perf_counter``. Run on one thread:

    OMP_NUM_THREADS=1 python benchmarks/ekf_latency.py --steps 2000
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

from filters.ekf import EKF, AugmentedEKF
from training.simulate import sample_instances


def time_steps(filt, u: np.ndarray, y: np.ndarray, warmup: int = 50) -> np.ndarray:
    """Milliseconds of each ``filt.step`` over the stream (after ``warmup`` untimed steps)."""
    for k in range(warmup):
        filt.step(u[k], y[k])
    filt.reset()
    ms = np.empty(len(u))
    for k in range(len(u)):
        t0 = time.perf_counter()
        filt.step(u[k], y[k])
        ms[k] = (time.perf_counter() - t0) * 1e3
    return ms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2000, help="samples streamed per backend")
    ap.add_argument("--seed", type=int, default=0, help="seed of the instance")
    args = ap.parse_args()
    torch.set_num_threads(1)
    d = sample_instances(1, args.steps, torch.Generator().manual_seed(args.seed))
    u, y, p = d["u"][0].numpy(), d["y"][0].numpy(), d["params"][0].numpy()
    backends = {
        "ekf_casadi": lambda: EKF(p, engine="casadi"),
        "ekf_filterpy": lambda: EKF(p, engine="filterpy"),
        "ekf_augmented_casadi": lambda: AugmentedEKF(p, engine="casadi"),
        "ekf_augmented_filterpy": lambda: AugmentedEKF(p, engine="filterpy"),
    }
    out: dict = {"steps": args.steps, "machine": platform.processor() or platform.machine(),
                 "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "ms_per_step": {}}
    for name, make in backends.items():
        ms = time_steps(make(), u, y)
        out["ms_per_step"][name] = {"p50": float(np.percentile(ms, 50)),
                                    "p99": float(np.percentile(ms, 99)),
                                    "mean": float(ms.mean())}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
