"""Speed of the batched class simulator (JSON out): can it make training batches on the fly?

    python -m benchmarks.simulate_speed --repeats 10

Times ``training.simulate.sample_instances`` (draws, rejection, true and noiseless
trajectories) for a batch of 32 x 500 samples and for a pool of 1024 x 500, on one thread.
Goal: a 32 x 500 batch in under 50 ms on one core.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from training.simulate import sample_instances


def time_call(n: int, T: int, repeats: int, seed: int) -> dict:
    gen = torch.Generator().manual_seed(seed)
    sample_instances(n, T, gen)  # warm-up
    ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sample_instances(n, T, gen)
        ms.append((time.perf_counter() - t0) * 1e3)
    return {"n": n, "T": T, "p50_ms": float(np.median(ms)), "min_ms": float(np.min(ms)),
            "per_32_instances_ms": float(np.median(ms)) * 32 / n}


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.simulate_speed", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    out = {"batch": time_call(32, 500, args.repeats, args.seed),
           "pool": time_call(1024, 500, max(2, args.repeats // 4), args.seed),
           "goal_ms_per_32x500": 50.0}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
