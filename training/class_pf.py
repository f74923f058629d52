"""Bootstrap particle filter over the class prior: an offline reference estimator.

Each particle is a whole instance hypothesis: the 19 parameters and the state, drawn
from SPEC 1's prior (``nominal (1 + 0.2 U)``, ``x_s (1 + 0.2 U)``). The filter knows the
class and nothing about the instance, like the meta-filter, so its error is a reference
for what a model-free estimator can reach (slow: tens of thousands of particles).

At each sample k (the EKFs' order): weight the particles by ``N(y[k]; P2, R)`` (zero
weight outside the physical range, which the class never visits), output the weighted
mean and std of the state, resample systematically when ESS < N/2 with a small
multiplicative jitter on the parameters (clipped to the prior's box, so the parameter
cloud does not collapse to the few initial values that survive), then propagate with
``RK4(x, u[k]; p) + w``, ``w ~ N(0, Q)``, batched in numpy over the particles.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service import plant
from service.filters.base import Estimate
from service.filters.ekf import as_vector
from training.simulate import DEFAULT_PRIOR, ClassPrior

NOMINAL = np.array(plant.NOMINAL)


class ClassParticleFilter:
    """``class_pf``: a :class:`~service.filters.base.StreamingFilter` over the class prior.

    n_particles: N; seed: the filter's own RNG (``reset`` replays it, so a stream gives the
    same estimates every time); jitter: std of the multiplicative parameter jitter applied
    at each resampling, relative (0.001 = 0.1%; uniform, clipped to the box); prior: the
    class (SPEC 1 defaults).
    Particles: ``self.p`` (19, N), ``self.x`` (2, N) (one contiguous row per component, so
    each batched operation runs on contiguous memory), log-weights ``self.logw`` (N,).
    """

    name = "class_pf"

    def __init__(self, n_particles: int = 20000, seed: int = 0, jitter: float = 0.001,
                 prior: ClassPrior = DEFAULT_PRIOR):
        if int(n_particles) < 2:
            raise ValueError(f"n_particles must be >= 2, got {n_particles}")
        if not (np.isfinite(jitter) and jitter >= 0):
            raise ValueError(f"jitter must be finite and >= 0, got {jitter}")
        self.n_particles, self.seed, self.jitter, self.prior = int(n_particles), seed, jitter, prior
        self._lo = (NOMINAL * (1 - prior.param_spread))[:, None]  # the prior's box
        self._hi = (NOMINAL * (1 + prior.param_spread))[:, None]
        self._q_std = np.sqrt(np.array(prior.q_diag))[:, None]
        self.reset()

    def reset(self) -> None:
        """Redraw the particles from the prior with the filter's seed; next step is k = 0."""
        N, pr = self.n_particles, self.prior
        self.rng = np.random.default_rng(self.seed)
        p = NOMINAL * (1 + pr.param_spread * self.rng.uniform(-1, 1, (N, plant.N_PARAMS)))
        x = np.array(plant.X_S) * (1 + pr.x0_spread * self.rng.uniform(-1, 1, (N, 2)))
        self.p, self.x = np.ascontiguousarray(p.T), np.ascontiguousarray(x.T)
        self.logw = np.zeros(N)
        self.k = 0
        self.n_resampled = 0

    def step(self, u, y) -> Estimate:
        """Feed ``u[k]`` (2,), ``y[k]`` (1,); return the posterior mean and std of x[k].

        Raises ``ValueError`` for malformed input, ``FloatingPointError`` when no particle
        explains ``y[k]`` (all weights zero); the filter is then left as before the call.
        """
        u = as_vector(u, plant.NU, "u")
        y = as_vector(y, plant.NY, "y")
        rng_state = self.rng.bit_generator.state
        x, p = self.x, self.p
        # Update: log N(y; P2, R), -inf outside the physical range (and for NaN states).
        X2, P2 = x
        ok = (X2 > 0) & (X2 <= 100) & (P2 > 0)
        with np.errstate(invalid="ignore"):
            logw = self.logw - 0.5 * (y[0] - P2) ** 2 / self.prior.r_var
        logw = np.where(ok, logw, -np.inf)
        top = logw.max()
        if not np.isfinite(top):
            raise FloatingPointError(f"{self.name}: no particle explains y[{self.k}]="
                                     f"{y[0]}; filter state left unchanged")
        w = np.exp(logw - top)
        w /= w.sum()
        x_hat = x @ w
        x_std = np.sqrt(np.maximum(((x - x_hat[:, None]) ** 2) @ w, 0.0))
        # Resample when the effective sample size drops below N/2.
        if 1.0 / (w @ w) < 0.5 * self.n_particles:
            idx = self._systematic(w)
            x, p = x[:, idx], p[:, idx]
            if self.jitter > 0:
                # Uniform with std `jitter` (sqrt(3) half-width): as good as a Gaussian
                # jitter here and an order of magnitude cheaper to draw for 19 x N.
                r = self.rng.random(p.shape)
                p = np.clip(p * (1 + self.jitter * np.sqrt(3.0) * (2.0 * r - 1.0)),
                            self._lo, self._hi)
            logw = np.zeros(self.n_particles)
            resampled = 1
        else:
            with np.errstate(divide="ignore"):
                logw = np.log(w)  # normalised; -inf where w == 0
            resampled = 0
        # Predict: x[k+1] = RK4(x[k], u[k]; p) + w[k], batched over particles.
        with np.errstate(all="ignore"):  # diverging particles get zero weight next step
            x_next = np.stack(plant.rk4_step(x, u, p, self.prior.Ts))
        x_next += self._q_std * self.rng.standard_normal(x_next.shape)
        if not (np.isfinite(x_hat).all() and np.isfinite(x_std).all()):
            self.rng.bit_generator.state = rng_state
            raise FloatingPointError(f"{self.name}: non-finite estimate at k={self.k}; "
                                     "filter state left unchanged")
        self.x, self.p, self.logw = x_next, p, logw
        self.n_resampled += resampled
        est = Estimate(self.k, x_hat, x_std)
        self.k += 1
        return est

    @property
    def param_mean(self) -> np.ndarray:
        """(19,) weighted mean of the parameter particles."""
        w = np.exp(self.logw - self.logw.max())
        return self.p @ (w / w.sum())

    def _systematic(self, w: np.ndarray) -> np.ndarray:
        """Systematic resampling: N indices, one uniform offset on a regular grid."""
        N = self.n_particles
        positions = (self.rng.random() + np.arange(N)) / N
        return np.minimum(np.searchsorted(np.cumsum(w), positions), N - 1)


def main(argv: list[str] | None = None) -> dict:
    """Measure the filter's RMSE on an experiment set, or on one drawn like
    ``training.dataset`` (``--help``)."""
    import argparse
    import json
    import time

    import torch
    from tqdm import tqdm

    from training.io import load_experiments
    from training.simulate import sample_instances

    ap = argparse.ArgumentParser(
        prog="python -m training.class_pf",
        description="RMSE of the class particle filter (the Bayes filter of the class prior, "
                    "the reference of what the class allows) on an experiment set of any "
                    "input kind (--test-set), or on instances drawn like `training.dataset "
                    "--n N --T T --seed S` (true and noiseless state).")
    ap.add_argument("--test-set", default=None, help="experiment set (.npz, SPEC 4); "
                    "without it the set is drawn from --n, --T, --seed (PRBS inputs)")
    ap.add_argument("--n", type=int, default=100, help="instances in the drawn set")
    ap.add_argument("--T", type=int, default=500, help="samples per drawn instance")
    ap.add_argument("--seed", type=int, default=1, help="seed of the drawn set")
    ap.add_argument("--limit", type=int, default=None, help="filter only the first L instances")
    ap.add_argument("--particles", type=int, default=20000, help="particles N")
    ap.add_argument("--jitter", type=float, default=0.001, help="parameter jitter (relative std)")
    ap.add_argument("--pf-seed", type=int, default=0, help="the filter's own seed")
    ap.add_argument("--split", type=int, default=200,
                    help="also report the RMSE over k < SPLIT and k >= SPLIT (default 200)")
    ap.add_argument("--json", default=None, help="also write the result to this file")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.test_set:
        d = {k: torch.as_tensor(v) for k, v in load_experiments(args.test_set).items()
             if k in ("u", "y", "x", "x_noiseless")}
        source = args.test_set
    else:
        d = sample_instances(args.n, args.T, torch.Generator().manual_seed(args.seed))
        source = f"drawn: n={args.n} T={args.T} seed={args.seed}"
    N, T = d["u"].shape[:2]
    n = min(args.limit or N, N)
    u, y = d["u"][:n].numpy(), d["y"][:n].numpy()
    x_hat = np.empty((n, T, 2))
    t0 = time.perf_counter()
    for i in tqdm(range(n), desc="class_pf", unit="inst"):
        pf = ClassParticleFilter(args.particles, seed=args.pf_seed, jitter=args.jitter)
        x_hat[i] = [pf.step(u[i, k], y[i, k]).x_hat for k in range(T)]
    ms = (time.perf_counter() - t0) / (n * T) * 1e3

    def rmse(k0: int, k1: int | None) -> dict:
        return {key: np.sqrt(((x_hat[:, k0:k1] - d[key][:n, k0:k1].numpy()) ** 2)
                             .mean(axis=(0, 1))).tolist() for key in ("x", "x_noiseless")}

    out = {"set": source, "instances": n, "T": T, "particles": args.particles,
           "jitter": args.jitter, "rmse": rmse(0, None), "ms_per_step": ms}
    if 0 < args.split < T:
        out[f"rmse_first{args.split}"] = rmse(0, args.split)
        out[f"rmse_after{args.split}"] = rmse(args.split, None)
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
