"""Instances of the evaporation-process class and their batched torch simulation (SPEC 1).

An *instance* is: 19 parameters ``nominal * (1 + 0.2 U[-1,1])``, an initial state
``x_s * (1 + 0.2 U[-1,1])``, an input around ``u_s`` of one of the kinds of
:data:`INPUT_KINDS` (the paper's PRBS by default, SPEC 1.4) and the noise sequences
``w ~ N(0, diag(0.5, 0.5))``, ``v ~ N(0, 2)``. :func:`sample_instances` draws instances
with an explicit ``torch.Generator`` and rejects (and redraws) any whose true or noiseless
trajectory leaves the physical range ``0 < X2 <= 100``, ``P2 > 0``.

Every instance is simulated with the one RK4 map of :mod:`plants.evaporator`, batched over
instances: the true trajectory (with ``w``) and the noiseless one (``w = 0``) are stepped
together as one batch of ``2n``, so a call costs about the same for 32 instances as for
a thousand (the cost is Python per-op overhead, not arithmetic).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from plants import evaporator as plant

# Input kinds (SPEC 1.4). Every kind is piecewise constant in u_s +/- band except ``sines``,
# which is smooth: it is kept out of the training mixture, to judge the model on an input
# shape it never saw.
INPUT_KINDS = ("prbs", "slow_prbs", "steps", "operating", "sines", "mixture")

# The training prior: every kind a plant in operation sees, with the paper's PRBS kept as a
# large share. Within the mixture the slow PRBS draws its amplitude and hold range widely.
MIXTURE = (("prbs", 0.30), ("steps", 0.25), ("slow_prbs", 0.20), ("operating", 0.25))
MIXTURE_SLOW_AMPLITUDE = (2.0, 20.0)
MIXTURE_SLOW_HOLD = (10, 300)


@dataclass(frozen=True)
class ClassPrior:
    """The distribution of instances (SPEC 1 defaults)."""

    param_spread: float = 0.2  # each parameter * (1 + spread * U[-1, 1])
    x0_spread: float = 0.2  # x0 = x_s * (1 + spread * U[-1, 1]) per component
    inputs: str = "prbs"  # input kind, one of INPUT_KINDS
    prbs_amplitude: float = 20.0  # u = u_s +/- amplitude, per channel
    hold_min: int = 2  # PRBS hold length, uniform integer in [hold_min, hold_max]
    hold_max: int = 10
    band: float = 20.0  # steps, operating, sines: levels in u_s +/- band
    slow_amplitude: tuple[float, float] = (10.0, 10.0)  # slow_prbs: amplitude ~ U[lo, hi]
    slow_hold: tuple[int, int] = (10, 100)  # slow_prbs: hold ~ uniform integer in [lo, hi]
    step_hold_max: int = 500  # steps: hold lengths log-uniform over 1..step_hold_max
    rest_fraction: tuple[float, float] = (0.1, 0.5)  # operating: at rest for U[lo, hi] * T
    sine_period: tuple[float, float] = (30.0, 400.0)  # sines: period log-uniform [s]
    mixture: tuple[tuple[str, float], ...] = MIXTURE  # (kind, weight) of ``mixture``
    q_diag: tuple[float, float] = plant.Q_DIAG  # process-noise covariance
    r_var: float = plant.R_VAR  # measurement-noise variance
    Ts: float = plant.TS


DEFAULT_PRIOR = ClassPrior()


def _uniform(n: int, m: int, gen: torch.Generator, device) -> torch.Tensor:
    """(n, m) draws from U[-1, 1], float64."""
    return torch.rand(n, m, generator=gen, dtype=torch.float64, device=device) * 2.0 - 1.0


def sample_params(n: int, gen: torch.Generator, prior: ClassPrior = DEFAULT_PRIOR, device="cpu"):
    """(n, 19) parameters in ``plant.PARAM_NAMES`` order."""
    nominal = torch.tensor(plant.NOMINAL, dtype=torch.float64, device=device)
    return nominal * (1.0 + prior.param_spread * _uniform(n, plant.N_PARAMS, gen, device))


def sample_x0(n: int, gen: torch.Generator, prior: ClassPrior = DEFAULT_PRIOR, device="cpu"):
    """(n, 2) initial states."""
    x_s = torch.tensor(plant.X_S, dtype=torch.float64, device=device)
    return x_s * (1.0 + prior.x0_spread * _uniform(n, plant.NX, gen, device))


def _level_index(holds: torch.Tensor, T: int) -> torch.Tensor:
    """(R, T) index of the level in force at each sample, for hold lengths holds (R, L)."""
    ends = torch.cumsum(holds, dim=1)  # the level i covers [ends[i-1], ends[i])
    k = torch.arange(T, device=holds.device).expand(len(holds), T).contiguous()
    return torch.searchsorted(ends, k, right=True)


def _per_channel(a: torch.Tensor, n: int, T: int) -> torch.Tensor:
    """(n * 2, T) rows (instance-major, then channel) -> (n, T, 2) float64."""
    return a.reshape(n, plant.NU, T).transpose(1, 2).to(torch.float64)


def sample_prbs(n: int, T: int, gen: torch.Generator, prior: ClassPrior = DEFAULT_PRIOR,
                device="cpu", hold: tuple[int, int] | None = None) -> torch.Tensor:
    """(n, T, 2) signs in {-1, +1}: one independent PRBS per instance and channel.

    Random initial sign; each level is held for an integer number of samples drawn
    uniformly from ``hold`` = (lo, hi) (default ``hold_min..hold_max``), then the sign flips.
    """
    lo, hi = hold or (prior.hold_min, prior.hold_max)
    n_levels = T // lo + 1  # enough levels to cover T samples
    holds = torch.randint(lo, hi + 1, (n * plant.NU, n_levels), generator=gen, device=device)
    level = _level_index(holds, T)
    sign0 = torch.randint(0, 2, (n * plant.NU, 1), generator=gen, device=device) * 2 - 1
    return _per_channel(sign0 * (1 - 2 * (level % 2)), n, T)


def sample_steps(n: int, T: int, gen: torch.Generator, band: float, hold_max: int,
                 device="cpu") -> torch.Tensor:
    """(n, T, 2) offsets from u_s: each hold's level uniform in [-band, band] per channel,
    hold lengths log-uniform over 1..hold_max (as many short moves as long rests)."""
    R = n * plant.NU
    log_hold = torch.rand(R, T, generator=gen, dtype=torch.float64, device=device)
    holds = torch.exp(log_hold * math.log(hold_max + 1)).long().clamp(1, hold_max)
    levels = band * _uniform(R, T, gen, device)  # T levels are enough: holds are >= 1
    return _per_channel(torch.gather(levels, 1, _level_index(holds, T)), n, T)


def sample_sines(n: int, T: int, gen: torch.Generator, band: float,
                 period: tuple[float, float], device="cpu") -> torch.Tensor:
    """(n, T, 2) offsets from u_s: one sinusoid per channel, amplitude U[band/4, band],
    period log-uniform over ``period`` samples, random phase (smooth: not in the prior)."""
    R = n * plant.NU
    r = torch.rand(R, 3, generator=gen, dtype=torch.float64, device=device)
    amp = band * (0.25 + 0.75 * r[:, :1])
    lo, hi = math.log(period[0]), math.log(period[1])
    per = torch.exp(lo + (hi - lo) * r[:, 1:2])
    k = torch.arange(T, dtype=torch.float64, device=device)
    return _per_channel(amp * torch.sin(2 * math.pi * (k / per + r[:, 2:3])), n, T)


def sample_inputs(n: int, T: int, gen: torch.Generator, prior: ClassPrior = DEFAULT_PRIOR,
                  device="cpu") -> torch.Tensor:
    """(n, T, 2) inputs u of the prior's kind (:data:`INPUT_KINDS`), absolute units."""
    u_s = torch.tensor(plant.U_S, dtype=torch.float64, device=device)
    return u_s + _input_offsets(prior.inputs, n, T, gen, prior, device)


def _input_offsets(kind: str, n: int, T: int, gen: torch.Generator, prior: ClassPrior,
                   device) -> torch.Tensor:
    if kind == "prbs":
        return prior.prbs_amplitude * sample_prbs(n, T, gen, prior, device)
    if kind == "slow_prbs":
        lo, hi = prior.slow_amplitude
        amp = lo + (hi - lo) * torch.rand(n, 1, plant.NU, generator=gen, dtype=torch.float64,
                                          device=device)
        return amp * sample_prbs(n, T, gen, prior, device, hold=prior.slow_hold)
    if kind == "steps":
        return sample_steps(n, T, gen, prior.band, prior.step_hold_max, device)
    if kind == "operating":  # at rest at exactly u_s (both channels), then steps
        lo, hi = prior.rest_fraction
        frac = lo + (hi - lo) * torch.rand(n, 1, generator=gen, dtype=torch.float64,
                                           device=device)
        rest = (frac * T).long()  # (n, 1)
        k = torch.arange(T, device=device)
        off = sample_steps(n, T, gen, prior.band, prior.step_hold_max, device)
        return off * (k[None, :] >= rest)[:, :, None]
    if kind == "sines":
        return sample_sines(n, T, gen, prior.band, prior.sine_period, device)
    if kind == "mixture":
        kinds = [k for k, _ in prior.mixture]
        weights = torch.tensor([w for _, w in prior.mixture], dtype=torch.float64)
        bounds = torch.cumsum(weights / weights.sum(), 0)[:-1].contiguous().to(device)
        which = torch.searchsorted(bounds, torch.rand(n, generator=gen, dtype=torch.float64,
                                                      device=device))
        inner = dataclasses.replace(prior, slow_amplitude=MIXTURE_SLOW_AMPLITUDE,
                                    slow_hold=MIXTURE_SLOW_HOLD)
        out = torch.empty(n, T, plant.NU, dtype=torch.float64, device=device)
        for i, k in enumerate(kinds):
            rows = (which == i).nonzero().flatten()
            if len(rows):
                out[rows] = _input_offsets(k, len(rows), T, gen, inner, device)
        return out
    raise ValueError(f"unknown input kind {kind!r}; choose one of {', '.join(INPUT_KINDS)}")


def simulate(params: torch.Tensor, x0: torch.Tensor, u: torch.Tensor,
             w: torch.Tensor | None = None, Ts: float = plant.TS) -> torch.Tensor:
    """States x[0..T-1] of ``x[k+1] = RK4(x[k], u[k]) + w[k]`` from ``x[0] = x0``.

    params (B, 19), x0 (B, 2), u (B, T, 2), w (B, T, 2) or None (noiseless).
    Returns x (B, T, 2), float64 like the inputs, on their device.

    The loop over samples is Python-overhead bound. On the CPU it runs on numpy views of
    the same memory, whose per-operation cost on small arrays is about 4x lower than
    torch's; on an accelerator it runs on the tensors themselves.
    """
    T = u.shape[1]
    on_cpu = x0.device.type == "cpu"
    conv = (lambda t: t.detach().numpy()) if on_cpu else (lambda t: t)
    p = [conv(pi) for pi in params.unbind(-1)]
    u1, u2 = conv(u[..., 0].T.contiguous()), conv(u[..., 1].T.contiguous())  # (T, B)
    wt = None if w is None else conv(w.permute(2, 1, 0).contiguous())  # (2, T, B)
    x = (conv(x0[:, 0]), conv(x0[:, 1]))
    xs = [x]
    for k in range(T - 1):
        x = plant.rk4_step(x, (u1[k], u2[k]), p, Ts)
        if wt is not None:
            x = (x[0] + wt[0, k], x[1] + wt[1, k])
        xs.append(x)
    if on_cpu:
        return torch.from_numpy(np.stack([np.stack(xi, axis=-1) for xi in xs], axis=1))
    return torch.stack([torch.stack(xi, dim=-1) for xi in xs], dim=1)


def in_physical_range(x: torch.Tensor) -> torch.Tensor:
    """(B,) bool: every sample of x (B, T, 2) has 0 < X2 <= 100 and P2 > 0 (NaN fails)."""
    X2, P2 = x[..., 0], x[..., 1]
    return ((X2 > 0) & (X2 <= 100) & (P2 > 0)).all(dim=1)


def _draw(n: int, T: int, gen: torch.Generator, prior: ClassPrior, device) -> dict:
    """n candidate instances, not yet checked against the physical range."""
    params = sample_params(n, gen, prior, device)
    x0 = sample_x0(n, gen, prior, device)
    u = sample_inputs(n, T, gen, prior, device)
    q_std = torch.tensor(prior.q_diag, dtype=torch.float64, device=device).sqrt()
    w = torch.randn(n, T, plant.NX, generator=gen, dtype=torch.float64, device=device) * q_std
    v = torch.randn(n, T, plant.NY, generator=gen, dtype=torch.float64, device=device)
    v = v * prior.r_var**0.5
    # True and noiseless trajectories in one batch of 2n (the noiseless one has w = 0).
    both = simulate(torch.cat([params, params]), torch.cat([x0, x0]), torch.cat([u, u]),
                    torch.cat([w, torch.zeros_like(w)]), prior.Ts)
    x, x_noiseless = both[:n], both[n:]
    y = x[..., 1:2] + v
    return {"u": u, "y": y, "x": x, "x_noiseless": x_noiseless, "params": params}


def sample_instances(n: int, T: int, gen: torch.Generator, prior: ClassPrior = DEFAULT_PRIOR,
                     device="cpu") -> dict:
    """n accepted instances of length T as float64 tensors.

    Returns a dict with ``u`` (n,T,2), ``y`` (n,T,1), ``x`` (n,T,2), ``x_noiseless``
    (n,T,2), ``params`` (n,19) and ``n_rejected`` (int). Candidates are drawn in rounds
    (about 7% are rejected), so the result depends only on ``gen``'s seed, n and T.
    """
    parts: dict[str, list[torch.Tensor]] = {}
    have, n_rejected = 0, 0
    while have < n:
        m = max(8, int((n - have) * 1.15) + 1)
        cand = _draw(m, T, gen, prior, device)
        ok = in_physical_range(cand["x"]) & in_physical_range(cand["x_noiseless"])
        n_rejected += int((~ok).sum())
        for key, val in cand.items():
            parts.setdefault(key, []).append(val[ok])
        have += int(ok.sum())
    out: dict = {key: torch.cat(vals)[:n] for key, vals in parts.items()}
    out["n_rejected"] = n_rejected
    return out
