"""Instances of a plant class and their batched torch simulation (SPEC 1, SPEC 11).

An *instance* of a class (:mod:`plants`; the evaporator unless the prior names another) is:
its parameters ``nominal * (1 + spread U[-1,1])``, an initial state
``x_s * (1 + x0_spread U[-1,1])``, an input around ``u_s`` of one of the kinds of
:data:`INPUT_KINDS` (the paper's PRBS by default, SPEC 1.4) and the noise sequences
``w ~ N(0, diag(Q))``, ``v ~ N(0, diag(R))`` (the evaporator: ``diag(0.5, 0.5)``, 2).
:func:`sample_instances` draws instances with an explicit ``torch.Generator`` and rejects
(and redraws) any whose true or noiseless trajectory leaves the states' physical range
(the evaporator: ``0 < X2 <= 100``, ``P2 > 0``).

Input levels are given relative to the class's band ``u_s +/- u_amplitude``: an amplitude
(or band) of 1 is the whole band, per channel (the evaporator: +/-20).

Every instance is simulated with the class's one RK4 map (``PlantClass.rk4``), batched over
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

from plants import mathns, registry
from plants.declaration import PlantClass

# Input kinds (SPEC 1.4). Every kind is piecewise constant in u_s +/- band except ``sines``,
# which is smooth: it is kept out of the training mixture, to judge the model on an input
# shape it never saw.
INPUT_KINDS = ("prbs", "slow_prbs", "steps", "operating", "sines", "mixture")

# The training prior: every kind a plant in operation sees, with the paper's PRBS kept as a
# large share. Within the mixture the slow PRBS draws its amplitude and hold range widely.
MIXTURE = (("prbs", 0.30), ("steps", 0.25), ("slow_prbs", 0.20), ("operating", 0.25))
MIXTURE_SLOW_AMPLITUDE = (0.1, 1.0)  # fractions of the band (the evaporator: 2..20)
MIXTURE_SLOW_HOLD = (10, 300)


@dataclass(frozen=True)
class ClassPrior:
    """The distribution of instances of the class ``plant`` (a built-in name or a file).

    Amplitudes and bands are fractions of the class's ``u_amplitude`` per channel. The
    spreads, noise and Ts default (None) to the class's own; the defaults of the other
    fields are SPEC 1's."""

    param_spread: float | tuple | None = None  # each parameter * (1 + spread * U[-1, 1])
    x0_spread: float | tuple | None = None  # x0 = x_s * (1 + spread * U[-1, 1]) per component
    inputs: str = "prbs"  # input kind, one of INPUT_KINDS
    prbs_amplitude: float = 1.0  # u = u_s +/- amplitude * u_amplitude, per channel
    hold_min: int = 2  # PRBS hold length, uniform integer in [hold_min, hold_max]
    hold_max: int = 10
    band: float = 1.0  # steps, operating, sines: levels in u_s +/- band * u_amplitude
    slow_amplitude: tuple[float, float] = (0.5, 0.5)  # slow_prbs: amplitude ~ U[lo, hi]
    slow_hold: tuple[int, int] = (10, 100)  # slow_prbs: hold ~ uniform integer in [lo, hi]
    step_hold_max: int = 500  # steps: hold lengths log-uniform over 1..step_hold_max
    rest_fraction: tuple[float, float] = (0.1, 0.5)  # operating: at rest for U[lo, hi] * T
    sine_period: tuple[float, float] = (30.0, 400.0)  # sines: period log-uniform [s]
    mixture: tuple[tuple[str, float], ...] = MIXTURE  # (kind, weight) of ``mixture``
    q_diag: tuple | None = None  # process-noise covariance diagonal
    r_var: float | tuple | None = None  # measurement-noise variance (diagonal)
    Ts: float | None = None
    plant: str = registry.DEFAULT  # the class: a built-in name or a plant-class file

    @property
    def cls(self) -> PlantClass:
        return registry.load(self.plant)


def class_prior(plant: str | PlantClass = registry.DEFAULT, **changes) -> ClassPrior:
    """The prior of a class with its spreads, noise and Ts written out (scalars where the
    class has one value for every component, as the evaporator does), and ``changes``."""
    pc = registry.load(plant)
    one = lambda v: v[0] if len(set(v)) == 1 else tuple(v)  # noqa: E731
    spec = plant if isinstance(plant, str) else registry.spec_of(pc)
    return ClassPrior(param_spread=one(pc.spread), x0_spread=one(pc.x0_spread),
                      q_diag=tuple(pc.Q), r_var=pc.R[0] if pc.ny == 1 else tuple(pc.R),
                      Ts=pc.Ts, plant=spec, **changes)


def resolved(prior: ClassPrior) -> dict:
    """The prior's spreads and noise as float64 tensors of the class's sizes, and Ts."""
    pc = prior.cls
    pick = lambda v, own: torch.tensor(own if v is None else v, dtype=torch.float64)  # noqa: E731
    return {"spread": pick(prior.param_spread, pc.spread).expand(len(pc.params)),
            "x0_spread": pick(prior.x0_spread, pc.x0_spread).expand(pc.nx),
            "q": pick(prior.q_diag, pc.Q).expand(pc.nx),
            "r": pick(prior.r_var, pc.R).expand(pc.ny),
            "Ts": pc.Ts if prior.Ts is None else prior.Ts}


DEFAULT_PRIOR = class_prior()


def _uniform(n: int, m: int, gen: torch.Generator, device) -> torch.Tensor:
    """(n, m) draws from U[-1, 1], float64."""
    return torch.rand(n, m, generator=gen, dtype=torch.float64, device=device) * 2.0 - 1.0


def sample_params(n: int, gen: torch.Generator, prior: ClassPrior = DEFAULT_PRIOR, device="cpu"):
    """(n, n_params) parameters in the class's ``param_names`` order."""
    pc = prior.cls
    nominal = torch.tensor(pc.nominal, dtype=torch.float64, device=device)
    spread = resolved(prior)["spread"].to(device)
    return nominal * (1.0 + spread * _uniform(n, len(pc.params), gen, device))


def sample_x0(n: int, gen: torch.Generator, prior: ClassPrior = DEFAULT_PRIOR, device="cpu"):
    """(n, nx) initial states."""
    pc = prior.cls
    x_s = torch.tensor(pc.x_s, dtype=torch.float64, device=device)
    return x_s * (1.0 + resolved(prior)["x0_spread"].to(device) * _uniform(n, pc.nx, gen, device))


def _level_index(holds: torch.Tensor, T: int) -> torch.Tensor:
    """(R, T) index of the level in force at each sample, for hold lengths holds (R, L)."""
    ends = torch.cumsum(holds, dim=1)  # the level i covers [ends[i-1], ends[i])
    k = torch.arange(T, device=holds.device).expand(len(holds), T).contiguous()
    return torch.searchsorted(ends, k, right=True)


def _per_channel(a: torch.Tensor, n: int, T: int) -> torch.Tensor:
    """(n * nu, T) rows (instance-major, then channel) -> (n, T, nu) float64."""
    return a.reshape(n, -1, T).transpose(1, 2).to(torch.float64)


def _row_scale(scale: torch.Tensor, n: int) -> torch.Tensor:
    """(nu,) per-channel scale -> (n * nu, 1), the rows of :func:`_per_channel`."""
    return scale.repeat(n)[:, None]


def sample_prbs(n: int, T: int, gen: torch.Generator, prior: ClassPrior = DEFAULT_PRIOR,
                device="cpu", hold: tuple[int, int] | None = None) -> torch.Tensor:
    """(n, T, nu) signs in {-1, +1}: one independent PRBS per instance and channel.

    Random initial sign; each level is held for an integer number of samples drawn
    uniformly from ``hold`` = (lo, hi) (default ``hold_min..hold_max``), then the sign flips.
    """
    lo, hi = hold or (prior.hold_min, prior.hold_max)
    n_levels = T // lo + 1  # enough levels to cover T samples
    nu = prior.cls.nu
    holds = torch.randint(lo, hi + 1, (n * nu, n_levels), generator=gen, device=device)
    level = _level_index(holds, T)
    sign0 = torch.randint(0, 2, (n * nu, 1), generator=gen, device=device) * 2 - 1
    return _per_channel(sign0 * (1 - 2 * (level % 2)), n, T)


def sample_steps(n: int, T: int, gen: torch.Generator, band: torch.Tensor, hold_max: int,
                 device="cpu") -> torch.Tensor:
    """(n, T, nu) offsets from u_s: each hold's level uniform in [-band, band] per channel
    (band (nu,), absolute), hold lengths log-uniform over 1..hold_max (as many short moves
    as long rests)."""
    R = n * len(band)
    log_hold = torch.rand(R, T, generator=gen, dtype=torch.float64, device=device)
    holds = torch.exp(log_hold * math.log(hold_max + 1)).long().clamp(1, hold_max)
    levels = _row_scale(band, n) * _uniform(R, T, gen, device)  # T levels: holds are >= 1
    return _per_channel(torch.gather(levels, 1, _level_index(holds, T)), n, T)


def sample_sines(n: int, T: int, gen: torch.Generator, band: torch.Tensor,
                 period: tuple[float, float], device="cpu") -> torch.Tensor:
    """(n, T, nu) offsets from u_s: one sinusoid per channel, amplitude U[band/4, band]
    (band (nu,), absolute), period log-uniform over ``period`` samples, random phase
    (smooth: not in the prior)."""
    R = n * len(band)
    r = torch.rand(R, 3, generator=gen, dtype=torch.float64, device=device)
    amp = _row_scale(band, n) * (0.25 + 0.75 * r[:, :1])
    lo, hi = math.log(period[0]), math.log(period[1])
    per = torch.exp(lo + (hi - lo) * r[:, 1:2])
    k = torch.arange(T, dtype=torch.float64, device=device)
    return _per_channel(amp * torch.sin(2 * math.pi * (k / per + r[:, 2:3])), n, T)


def sample_inputs(n: int, T: int, gen: torch.Generator, prior: ClassPrior = DEFAULT_PRIOR,
                  device="cpu") -> torch.Tensor:
    """(n, T, nu) inputs u of the prior's kind (:data:`INPUT_KINDS`), absolute units."""
    u_s = torch.tensor(prior.cls.u_s, dtype=torch.float64, device=device)
    return u_s + _input_offsets(prior.inputs, n, T, gen, prior, device)


def _input_offsets(kind: str, n: int, T: int, gen: torch.Generator, prior: ClassPrior,
                   device) -> torch.Tensor:
    pc = prior.cls
    amplitude = torch.tensor(pc.u_amplitude, dtype=torch.float64, device=device)
    band = prior.band * amplitude
    if kind == "prbs":
        return prior.prbs_amplitude * amplitude * sample_prbs(n, T, gen, prior, device)
    if kind == "slow_prbs":
        lo, hi = prior.slow_amplitude[0] * amplitude, prior.slow_amplitude[1] * amplitude
        amp = lo + (hi - lo) * torch.rand(n, 1, pc.nu, generator=gen, dtype=torch.float64,
                                          device=device)
        return amp * sample_prbs(n, T, gen, prior, device, hold=prior.slow_hold)
    if kind == "steps":
        return sample_steps(n, T, gen, band, prior.step_hold_max, device)
    if kind == "operating":  # at rest at exactly u_s (both channels), then steps
        lo, hi = prior.rest_fraction
        frac = lo + (hi - lo) * torch.rand(n, 1, generator=gen, dtype=torch.float64,
                                           device=device)
        rest = (frac * T).long()  # (n, 1)
        k = torch.arange(T, device=device)
        off = sample_steps(n, T, gen, band, prior.step_hold_max, device)
        return off * (k[None, :] >= rest)[:, :, None]
    if kind == "sines":
        return sample_sines(n, T, gen, band, prior.sine_period, device)
    if kind == "mixture":
        kinds = [k for k, _ in prior.mixture]
        weights = torch.tensor([w for _, w in prior.mixture], dtype=torch.float64)
        bounds = torch.cumsum(weights / weights.sum(), 0)[:-1].contiguous().to(device)
        which = torch.searchsorted(bounds, torch.rand(n, generator=gen, dtype=torch.float64,
                                                      device=device))
        inner = dataclasses.replace(prior, slow_amplitude=MIXTURE_SLOW_AMPLITUDE,
                                    slow_hold=MIXTURE_SLOW_HOLD)
        out = torch.empty(n, T, pc.nu, dtype=torch.float64, device=device)
        for i, k in enumerate(kinds):
            rows = (which == i).nonzero().flatten()
            if len(rows):
                out[rows] = _input_offsets(k, len(rows), T, gen, inner, device)
        return out
    raise ValueError(f"unknown input kind {kind!r}; choose one of {', '.join(INPUT_KINDS)}")


def simulate(params: torch.Tensor, x0: torch.Tensor, u: torch.Tensor,
             w: torch.Tensor | None = None, Ts: float | None = None,
             plant: str | PlantClass = registry.DEFAULT) -> torch.Tensor:
    """States x[0..T-1] of ``x[k+1] = RK4(x[k], u[k]) + w[k]`` from ``x[0] = x0``.

    params (B, n_params), x0 (B, nx), u (B, T, nu), w (B, T, nx) or None (noiseless); Ts
    the class's by default. Returns x (B, T, nx), float64 like the inputs, on their device.

    The loop over samples is Python-overhead bound. On the CPU it runs on numpy views of
    the same memory, whose per-operation cost on small arrays is about 4x lower than
    torch's; on an accelerator it runs on the tensors themselves.
    """
    pc = registry.load(plant)
    T = u.shape[1]
    on_cpu = x0.device.type == "cpu"
    conv = (lambda t: t.detach().numpy()) if on_cpu else (lambda t: t)
    m = mathns.NUMPY if on_cpu else mathns.TORCH
    # Each parameter's components contiguous (a row of params.T): numpy is faster on them
    # than on strided columns of params.
    step = pc.stepper(pc.named(list(conv(params.T.contiguous()))), m, Ts)
    uk = conv(u.permute(1, 2, 0).contiguous())  # (T, nu, B): uk[k] is sample k's inputs
    wt = None if w is None else conv(w.permute(1, 2, 0).contiguous())  # (T, nx, B)
    x = tuple(conv(x0[:, i]) for i in range(pc.nx))
    xs = [x]
    for k in range(T - 1):
        x = step(x, uk[k])
        if wt is not None:
            x = tuple([xi + wi for xi, wi in zip(x, wt[k], strict=True)])
        xs.append(x)
    if on_cpu:  # one copy of (T, nx, B) into (B, T, nx), not a stack per sample
        return torch.from_numpy(np.ascontiguousarray(np.asarray(xs).transpose(2, 0, 1)))
    return torch.stack([torch.stack(xi, dim=-1) for xi in xs], dim=1)


def outputs(params: torch.Tensor, x: torch.Tensor, u: torch.Tensor,
            plant: str | PlantClass = registry.DEFAULT) -> torch.Tensor:
    """Noiseless outputs h(x, u, p) (B, T, ny) of states x (B, T, nx) under inputs u."""
    pc = registry.load(plant)
    on_cpu = x.device.type == "cpu"
    conv = (lambda t: t.detach().numpy()) if on_cpu else (lambda t: t)
    m = mathns.NUMPY if on_cpu else mathns.TORCH
    p = pc.named([conv(pi[:, None]) for pi in params.unbind(-1)])
    ys = pc.output([conv(x[..., i]) for i in range(pc.nx)],
                   [conv(u[..., j]) for j in range(pc.nu)], p, m)
    shape = x.shape[:2]
    if on_cpu:
        return torch.from_numpy(np.stack([np.broadcast_to(y, shape) for y in ys], axis=-1))
    return torch.stack([torch.broadcast_to(torch.as_tensor(y), shape) for y in ys], dim=-1)


def in_physical_range(x: torch.Tensor, plant: str | PlantClass = registry.DEFAULT
                      ) -> torch.Tensor:
    """(B,) bool: every sample of x (B, T, nx) lies in each state's ``low < x <= high``
    (the evaporator: 0 < X2 <= 100 and P2 > 0); NaN fails."""
    ok = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
    for i, v in enumerate(registry.load(plant).states):
        xi = x[..., i]
        inside = xi == xi  # NaN fails
        if v.low is not None:
            inside = inside & (xi > v.low)
        if v.high is not None:
            inside = inside & (xi <= v.high)
        ok = ok & inside.all(dim=1)
    return ok


def _draw(n: int, T: int, gen: torch.Generator, prior: ClassPrior, device) -> dict:
    """n candidate instances, not yet checked against the physical range."""
    pc, r = prior.cls, resolved(prior)
    params = sample_params(n, gen, prior, device)
    x0 = sample_x0(n, gen, prior, device)
    u = sample_inputs(n, T, gen, prior, device)
    q_std = r["q"].to(device).sqrt()
    w = torch.randn(n, T, pc.nx, generator=gen, dtype=torch.float64, device=device) * q_std
    v = torch.randn(n, T, pc.ny, generator=gen, dtype=torch.float64, device=device)
    v = v * r["r"].to(device).sqrt()
    # True and noiseless trajectories in one batch of 2n (the noiseless one has w = 0).
    both = simulate(torch.cat([params, params]), torch.cat([x0, x0]), torch.cat([u, u]),
                    torch.cat([w, torch.zeros_like(w)]), r["Ts"], pc)
    x, x_noiseless = both[:n], both[n:]
    y = outputs(params, x, u, pc) + v
    return {"u": u, "y": y, "x": x, "x_noiseless": x_noiseless, "params": params}


def sample_instances(n: int, T: int, gen: torch.Generator, prior: ClassPrior = DEFAULT_PRIOR,
                     device="cpu") -> dict:
    """n accepted instances of length T as float64 tensors.

    Returns a dict with ``u`` (n,T,nu), ``y`` (n,T,ny), ``x`` (n,T,nx), ``x_noiseless``
    (n,T,nx), ``params`` (n,n_params) and ``n_rejected`` (int). Candidates are drawn in
    rounds (the evaporator: about 7% are rejected), so the result depends only on
    ``gen``'s seed, n and T (and the prior).
    """
    parts: dict[str, list[torch.Tensor]] = {}
    have, n_rejected = 0, 0
    while have < n:
        m = max(8, int((n - have) * 1.15) + 1)
        cand = _draw(m, T, gen, prior, device)
        pc = prior.cls
        ok = in_physical_range(cand["x"], pc) & in_physical_range(cand["x_noiseless"], pc)
        n_rejected += int((~ok).sum())
        for key, val in cand.items():
            parts.setdefault(key, []).append(val[ok])
        have += int(ok.sum())
    out: dict = {key: torch.cat(vals)[:n] for key, vals in parts.items()}
    out["n_rejected"] = n_rejected
    return out
