"""Speed of the batched class simulator (JSON out): can it make training batches on the fly?

    python -m benchmarks.simulate_speed --repeats 10 [--plant quadruple_tank]

Times ``training.simulate.sample_instances`` (draws, rejection, true and noiseless
trajectories) of a plant class (default the evaporator, PRBS inputs) for a batch of
32 x 500 samples and for a pool of 1024 x 500, on one thread.
Goal: a 32 x 500 batch in under 50 ms on one core.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from plants import registry
from training.simulate import DEFAULT_PRIOR, ClassPrior, class_prior, sample_instances


def time_call(n: int, T: int, repeats: int, seed: int,
              prior: ClassPrior = DEFAULT_PRIOR) -> dict:
    gen = torch.Generator().manual_seed(seed)
    sample_instances(n, T, gen, prior)  # warm-up
    ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sample_instances(n, T, gen, prior)
        ms.append((time.perf_counter() - t0) * 1e3)
    return {"n": n, "T": T, "p50_ms": float(np.median(ms)), "min_ms": float(np.min(ms)),
            "per_32_instances_ms": float(np.median(ms)) * 32 / n}


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.simulate_speed", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plant", default=registry.DEFAULT,
                    help="a built-in class or a plant-class file (default evaporator)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    prior = class_prior(args.plant)
    out = {"plant": prior.cls.name,
           "batch": time_call(32, 500, args.repeats, args.seed, prior),
           "pool": time_call(1024, 500, max(2, args.repeats // 4), args.seed, prior),
           "goal_ms_per_32x500": 50.0}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
