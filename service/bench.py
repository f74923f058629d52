"""Per-step latency of every backend on one experiment, side by side in one run (SPEC 5).

    python -m service.bench --model models/meta_filter.pt --steps 2000 --json bench.json

Backends: the paper's deployment (``meta_filter_full_window``: the whole sliding window
recomputed at every sample), the service's streaming path (``meta_filter``: KV cache,
rebuilt whenever it fills, see ``service.filters.meta``), and the EKFs (oracle, augmented,
nominal). Each step call is timed alone with ``perf_counter_ns``; torch runs on one thread.

The experiment is ``--instance`` of ``--test-set`` (SPEC 4 file; it must have at least
``--steps`` samples), or, without a set, one simulated instance of the nominal plant.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from service import plant
from service.filters.ekf import EKF, AugmentedEKF
from service.filters.meta import DEFAULT_MODEL, FullWindowMetaFilter, MetaFilter, load_meta_filter


def nominal_experiment(T: int, seed: int) -> dict:
    """One noisy trajectory of the nominal plant under a PRBS of SPEC 1 (for timing only)."""
    rng = np.random.default_rng(seed)
    holds = rng.integers(2, 11, size=(2, T))
    sign = np.stack([np.repeat((-1.0) ** np.arange(T), h)[:T] for h in holds], axis=-1)
    u = np.asarray(plant.U_S) + 20.0 * sign * rng.choice([-1.0, 1.0], size=2)
    p = np.asarray(plant.NOMINAL)
    x = np.empty((T, 2))
    x[0] = plant.X_S
    for k in range(T - 1):
        x[k + 1] = plant.rk4_step(x[k], u[k], p) + rng.normal(0.0, np.sqrt(plant.Q_DIAG))
    y = x[:, 1:2] + rng.normal(0.0, np.sqrt(plant.R_VAR), size=(T, 1))
    return {"u": u, "y": y, "params": p}


def load_experiment(path: str, instance: int, steps: int) -> dict:
    with np.load(path, allow_pickle=False) as f:
        u, y, params = f["u"][instance], f["y"][instance].reshape(-1, 1), f["params"][instance]
    if len(u) < steps:
        raise SystemExit(f"{path} has {len(u)} samples per instance; --steps {steps} needs more "
                         "(make a longer set with `python -m training.dataset --T ...`)")
    return {"u": u[:steps], "y": y[:steps], "params": params}


def time_steps(f, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Milliseconds per ``step`` call, (T,)."""
    f.reset()
    out = np.empty(len(u))
    for k in range(len(u)):
        t0 = time.perf_counter_ns()
        f.step(u[k], y[k])
        out[k] = (time.perf_counter_ns() - t0) * 1e-6
    return out


def summary(ms: np.ndarray) -> dict:
    return {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
            "mean": float(ms.mean()), "n": int(len(ms))}


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m service.bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=str(DEFAULT_MODEL), help="TorchScript meta-filter")
    ap.add_argument("--steps", type=int, default=2000, help="samples streamed per backend")
    ap.add_argument("--test-set", help="SPEC 4 experiment set (default: simulate one)")
    ap.add_argument("--instance", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulated experiment")
    ap.add_argument("--json", help="write the results here as well as to stdout")
    ap.add_argument("--no-full-window", action="store_true",
                    help="skip the (slow) full-window recompute")
    args = ap.parse_args()
    torch.set_num_threads(1)
    exp = (load_experiment(args.test_set, args.instance, args.steps) if args.test_set
           else nominal_experiment(args.steps, args.seed))
    engine = load_meta_filter(Path(args.model), max_streams=4)
    backends = {"meta_filter": MetaFilter(engine)}
    if not args.no_full_window:
        backends["meta_filter_full_window"] = FullWindowMetaFilter(engine)
    backends |= {"ekf_oracle": EKF(exp["params"]), "ekf_augmented": AugmentedEKF(exp["params"]),
                 "ekf_nominal": EKF(None)}
    for f in backends.values():  # warm-up: first calls allocate and compile
        time_steps(f, exp["u"][:20], exp["y"][:20])
    results = {name: summary(time_steps(f, exp["u"], exp["y"])) for name, f in backends.items()}
    out = {
        "steps": args.steps, "model": args.model, "n_ctx": engine.n_ctx,
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "torch_threads": torch.get_num_threads()},
        "latency_ms": results,
    }
    if "meta_filter_full_window" in results:
        out["streaming_speedup_mean"] = (results["meta_filter_full_window"]["mean"]
                                         / results["meta_filter"]["mean"])
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
