"""Bootstrap particle filter over the class prior: an offline reference estimator.

Each particle is a whole instance hypothesis: the parameters and the state, drawn from the
class's prior (the evaporator's: ``nominal (1 + 0.2 U)``, ``x_s (1 + 0.2 U)``). The filter
knows the class and nothing about the instance, like the meta-filter, so its error is a
reference for what a model-free estimator can reach (slow: tens of thousands of particles).
``ClassParticleFilter`` runs any class (its prior's ``plant``); ``ClassEKFParticleFilter``
is the evaporator's.

At each sample k (the EKFs' order): weight the particles by ``N(y[k]; h(x), R)`` (zero
weight outside the physical range, which the class never visits), output the weighted
mean and std of the state, resample systematically when ESS < N/2 with a small
multiplicative jitter on the parameters (clipped to the prior's box, so the parameter
cloud does not collapse to the few initial values that survive), then propagate with
``RK4(x, u[k]; p) + w``, ``w ~ N(0, Q)``, batched in numpy over the particles.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from filters.base import Estimate
from filters.ekf import as_vector
from plants import evaporator as plant
from plants import mathns
from training.simulate import DEFAULT_PRIOR, ClassPrior

NOMINAL = np.array(plant.NOMINAL)


class ClassParticleFilter:
    """``class_pf``: a :class:`~filters.base.StreamingFilter` over the class prior.

    n_particles: N; seed: the filter's own RNG (``reset`` replays it, so a stream gives the
    same estimates every time); jitter: std of the multiplicative parameter jitter applied
    at each resampling, relative (0.001 = 0.1%; uniform, clipped to the box); prior: the
    class's prior (default the evaporator's).
    Particles: ``self.p`` (n_params, N), ``self.x`` (nx, N) (one contiguous row per
    component, so each batched operation runs on contiguous memory), log-weights
    ``self.logw`` (N,).
    """

    name = "class_pf"

    def __init__(self, n_particles: int = 20000, seed: int = 0, jitter: float = 0.001,
                 prior: ClassPrior = DEFAULT_PRIOR):
        if int(n_particles) < 2:
            raise ValueError(f"n_particles must be >= 2, got {n_particles}")
        if not (np.isfinite(jitter) and jitter >= 0):
            raise ValueError(f"jitter must be finite and >= 0, got {jitter}")
        self.n_particles, self.seed, self.jitter, self.prior = int(n_particles), seed, jitter, prior
        self.pc = pc = prior.cls
        self._nominal = np.array(pc.nominal)
        self._spread = np.broadcast_to(np.asarray(prior.param_spread, dtype=float),
                                       (len(pc.nominal),))
        self._lo = (self._nominal * (1 - self._spread))[:, None]  # the prior's box
        self._hi = (self._nominal * (1 + self._spread))[:, None]
        self._q_std = np.sqrt(np.array(prior.q_diag))[:, None]
        self._r_var = np.broadcast_to(np.asarray(prior.r_var, dtype=float), (pc.ny,))
        self.reset()

    def reset(self) -> None:
        """Redraw the particles from the prior with the filter's seed; next step is k = 0."""
        N, pr, pc = self.n_particles, self.prior, self.pc
        self.rng = np.random.default_rng(self.seed)
        p = self._nominal * (1 + self._spread * self.rng.uniform(-1, 1, (N, len(pc.nominal))))
        x0_spread = np.broadcast_to(np.asarray(pr.x0_spread, dtype=float), (pc.nx,))
        x = np.array(pc.x_s) * (1 + x0_spread * self.rng.uniform(-1, 1, (N, pc.nx)))
        self.p, self.x = np.ascontiguousarray(p.T), np.ascontiguousarray(x.T)
        self.logw = np.zeros(N)
        self.k = 0
        self.n_resampled = 0

    def step(self, u, y) -> Estimate:
        """Feed ``u[k]`` (nu,), ``y[k]`` (ny,); return the posterior mean and std of x[k].

        Raises ``ValueError`` for malformed input, ``FloatingPointError`` when no particle
        explains ``y[k]`` (all weights zero); the filter is then left as before the call.
        """
        pc = self.pc
        u = as_vector(u, pc.nu, "u")
        y = as_vector(y, pc.ny, "y")
        rng_state = self.rng.bit_generator.state
        x, p = self.x, self.p
        # Update: log N(y; h(x), R), -inf outside the physical range (and for NaN states).
        ok = np.ones(self.n_particles, dtype=bool)
        for v, xi in zip(pc.states, x, strict=True):
            if v.low is not None:
                ok &= xi > v.low
            if v.high is not None:
                ok &= xi <= v.high
        with np.errstate(invalid="ignore"):
            h = pc.output(x, u, p, mathns.NUMPY)
            logw = self.logw
            for yj, hj, r in zip(y, h, self._r_var, strict=True):
                logw = logw - 0.5 * (yj - hj) ** 2 / r
        ok &= ~np.isnan(logw)
        logw = np.where(ok, logw, -np.inf)
        w = self._normalised(logw, y)
        x_hat = x @ w
        x_std = np.sqrt(np.maximum(((x - x_hat[:, None]) ** 2) @ w, 0.0))
        idx, p, logw = self._resample(w)
        if idx is not None:
            x = x[:, idx]
        # Predict: x[k+1] = RK4(x[k], u[k]; p) + w[k], batched over particles.
        with np.errstate(all="ignore"):  # diverging particles get zero weight next step
            x_next = np.stack(pc.rk4(x, u, p, mathns.NUMPY, Ts=self.prior.Ts))
        x_next += self._q_std * self.rng.standard_normal(x_next.shape)
        if not (np.isfinite(x_hat).all() and np.isfinite(x_std).all()):
            self.rng.bit_generator.state = rng_state
            raise FloatingPointError(f"{self.name}: non-finite estimate at k={self.k}; "
                                     "filter state left unchanged")
        self.x, self.p, self.logw = x_next, p, logw
        self.n_resampled += idx is not None
        est = Estimate(self.k, x_hat, x_std)
        self.k += 1
        return est

    @property
    def param_mean(self) -> np.ndarray:
        """(n_params,) weighted mean of the parameter particles."""
        w = np.exp(self.logw - self.logw.max())
        return self.p @ (w / w.sum())

    def _normalised(self, logw: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The weights exp(logw), summing to 1; FloatingPointError when all are zero."""
        top = logw.max()
        if not np.isfinite(top):
            raise FloatingPointError(f"{self.name}: no particle explains y[{self.k}]="
                                     f"{y[0]}; filter state left unchanged")
        w = np.exp(logw - top)
        return w / w.sum()

    def _resample(self, w: np.ndarray):
        """Resample when the effective sample size of the normalised weights w drops below
        N/2: (indices, the parameters resampled and jittered, zero log-weights); else
        (None, the parameters, log w)."""
        if 1.0 / (w @ w) >= 0.5 * self.n_particles:
            with np.errstate(divide="ignore"):
                return None, self.p, np.log(w)  # normalised; -inf where w == 0
        idx = self._systematic(w)
        p = self.p[:, idx]
        if self.jitter > 0:
            # Uniform with std `jitter` (sqrt(3) half-width): as good as a Gaussian jitter
            # here and an order of magnitude cheaper to draw for 19 x N.
            r = self.rng.random(p.shape)
            p = np.clip(p * (1 + self.jitter * np.sqrt(3.0) * (2.0 * r - 1.0)),
                        self._lo, self._hi)
        return idx, p, np.zeros(self.n_particles)

    def _systematic(self, w: np.ndarray) -> np.ndarray:
        """Systematic resampling: N indices, one uniform offset on a regular grid."""
        N = self.n_particles
        positions = (self.rng.random() + np.arange(N)) / N
        return np.minimum(np.searchsorted(np.cumsum(w), positions), N - 1)


class ClassEKFParticleFilter(ClassParticleFilter):
    """``class_ekf_pf``: particles over the 19 parameters only, each carrying an EKF of the
    state (a Rao-Blackwellised particle filter, with the state's Gaussian marginalised by
    the EKF instead of sampled).

    Why: the bootstrap filter above samples the process noise, so its weights carry that
    noise too; here a particle's weight is its EKF's predictive likelihood
    ``N(y[k]; P2[k|k-1], P22[k|k-1] + R)``, the evidence for its parameters alone. The state
    part is exact up to the EKF's linearisation (the oracle EKF, which is this filter with
    one particle at the true parameters, reaches X2 RMSE 1.3). Each particle's EKF starts
    from x_s with the prior's variance ``(x0_spread x_s)^2 / 3`` (uniform prior,
    moment-matched), or ``p0_diag``; the Jacobian of the RK4 step is taken by complex step
    (exact to rounding, like the oracle EKF's automatic one). The output is the mixture's
    mean and std. Unlike the bootstrap filter it does not weight out estimates outside the
    physical range. Measured (README): better than the bootstrap filter on some plants,
    worse on whole sets.
    """

    name = "class_ekf_pf"

    def __init__(self, n_particles: int = 5000, seed: int = 0, jitter: float = 0.001,
                 prior: ClassPrior = DEFAULT_PRIOR, p0_diag: tuple[float, float] | None = None):
        x_s = np.array(plant.X_S)
        self.p0_diag = (np.array(p0_diag, dtype=float) if p0_diag is not None
                        else (prior.x0_spread * x_s) ** 2 / 3.0)
        super().__init__(n_particles, seed, jitter, prior)

    def reset(self) -> None:
        super().reset()  # the parameters (and a sampled state, replaced here)
        N = self.n_particles
        self.x = np.repeat(np.array(plant.X_S, dtype=float)[:, None], N, axis=1)
        # The 2 x 2 covariances as three (N,) rows: P00, P01, P11.
        self.P = np.repeat(np.array([self.p0_diag[0], 0.0, self.p0_diag[1]])[:, None], N, axis=1)

    def step(self, u, y) -> Estimate:
        """Feed ``u[k]`` (2,), ``y[k]`` (1,); return the posterior mean and std of x[k]
        (errors as :meth:`ClassParticleFilter.step`)."""
        u = as_vector(u, plant.NU, "u")
        y = as_vector(y, plant.NY, "y")
        rng_state = self.rng.bit_generator.state
        x, (P00, P01, P11) = self.x, self.P
        # Update each particle's EKF with y[k] (H = [0, 1]) and weight it by the evidence.
        S = P11 + self.prior.r_var
        e = y[0] - x[1]
        with np.errstate(invalid="ignore", over="ignore"):
            logw = self.logw - 0.5 * (e * e / S + np.log(S))
        logw = np.where(np.isfinite(logw), logw, -np.inf)
        w = self._normalised(logw, y)
        K0, K1 = P01 / S, P11 / S
        x = np.stack([x[0] + K0 * e, x[1] + K1 * e])
        P00, P01, P11 = P00 - K0 * K0 * S, P01 - K0 * K1 * S, P11 - K1 * K1 * S
        # The mixture's moments: within-particle covariance plus the spread of the means.
        x_hat = x @ w
        d = x - x_hat[:, None]
        x_std = np.sqrt(np.maximum([(P00 + d[0] ** 2) @ w, (P11 + d[1] ** 2) @ w], 0.0))
        idx, p, logw = self._resample(w)
        if idx is not None:
            x, P00, P01, P11 = x[:, idx], P00[idx], P01[idx], P11[idx]
        # Predict: x = RK4(x, u[k]; p) and its Jacobian F by complex step (h = 1e-20: the
        # real part is the map itself, the imaginary part / h a column of F, to rounding).
        h = 1e-20
        with np.errstate(all="ignore"):
            c0 = np.stack(plant.rk4_step((x[0] + 1j * h, x[1].astype(complex)), u, p,
                                         self.prior.Ts))
            c1 = np.stack(plant.rk4_step((x[0].astype(complex), x[1] + 1j * h), u, p,
                                         self.prior.Ts))
        F00, F10, F01, F11 = c0[0].imag / h, c0[1].imag / h, c1[0].imag / h, c1[1].imag / h
        A00, A01 = F00 * P00 + F01 * P01, F00 * P01 + F01 * P11  # A = F P
        A10, A11 = F10 * P00 + F11 * P01, F10 * P01 + F11 * P11
        q0, q1 = self.prior.q_diag
        P_next = np.stack([A00 * F00 + A01 * F01 + q0, A00 * F10 + A01 * F11,
                           A10 * F10 + A11 * F11 + q1])
        if not (np.isfinite(x_hat).all() and np.isfinite(x_std).all()):
            self.rng.bit_generator.state = rng_state
            raise FloatingPointError(f"{self.name}: non-finite estimate at k={self.k}; "
                                     "filter state left unchanged")
        self.x, self.P, self.p, self.logw = c0.real, P_next, p, logw
        self.n_resampled += idx is not None
        est = Estimate(self.k, x_hat, x_std)
        self.k += 1
        return est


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
    ap.add_argument("--method", choices=["bootstrap", "ekf"], default="bootstrap",
                    help="bootstrap: particles over parameters and state (class_pf); ekf: "
                         "particles over the parameters, each with an EKF of the state "
                         "(class_ekf_pf, Rao-Blackwellised)")
    ap.add_argument("--particles", type=int, default=None,
                    help="particles N (default 20000 bootstrap, 5000 ekf)")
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
    cls = ClassParticleFilter if args.method == "bootstrap" else ClassEKFParticleFilter
    if args.particles is None:
        args.particles = 20000 if args.method == "bootstrap" else 5000
    for i in tqdm(range(n), desc=cls.name, unit="inst"):
        pf = cls(args.particles, seed=args.pf_seed, jitter=args.jitter)
        x_hat[i] = [pf.step(u[i, k], y[i, k]).x_hat for k in range(T)]
    ms = (time.perf_counter() - t0) / (n * T) * 1e3

    def rmse(k0: int, k1: int | None) -> dict:
        return {key: np.sqrt(((x_hat[:, k0:k1] - d[key][:n, k0:k1].numpy()) ** 2)
                             .mean(axis=(0, 1))).tolist() for key in ("x", "x_noiseless")}

    out = {"set": source, "filter": cls.name, "instances": n, "T": T, "particles": args.particles,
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
