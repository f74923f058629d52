"""Train the meta-filter on an endless stream of simulated instances of a plant class.

    python -m training.train --preset cpu --iters 12000 --out ~/.cache/evap/cpu \\
        --export models/meta_filter.pt
    python -m training.train --plant quadruple_tank --preset cpu --out checkpoints/quadruple_tank

``--plant`` names a built-in class or a plant-class file (default the evaporator): the
model's sizes, its physical range, its measurement skips and its normalisation follow
from the class, and the exported model names the class and its fingerprint.

A run that outlives one sitting writes its checkpoint into the repository and goes on from it
(one file per run, replaced by each continuation, with the run's history beside it):

    python -m training.train --preset cpu --n-head 2 --iters 40000 --out checkpoints/mix1 \\
        --stop-minutes 90          # first sitting: stops, checkpoints, exports
    python -m training.train --out checkpoints/mix1 --resume --stop-minutes 90   # later ones

On several processes or GPUs, the same command under ``torchrun`` (``--batch-size`` is then
the global batch; :mod:`training.distributed`)::

    torchrun --standalone --nproc-per-node 2 -m training.train --preset cpu --out runs/ddp

Batches are simulated on the fly (no fixed training set), with inputs drawn from the
documented mixture of every kind a plant in operation sees (``training.simulate.MIXTURE``,
recorded in the model's meta.json): a pool of trajectories twice as
long as the context is simulated, windows of ``n_ctx`` samples are cut from it and the pool
is renewed every few batches. Windows are of three kinds, the ones deployment meets:

* from sample 0 (``p_start``), where the initial-state transient is;
* *anchored* (``p_anchor``, models with ``anchor`` > 0): the first ``anchor`` samples, then,
  after a gap, ``n_ctx - anchor`` contiguous samples from later in the trajectory, as the
  service's streaming window holds them once a stream outgrows n_ctx;
* from a random mid-trajectory offset (the rest), as in the paper's sliding window.

The decoder is causal, so a window of ``n_ctx`` samples trains every length 1..n_ctx of it.

Loss (normalised units): MSE of the state head on the target state, plus a Gaussian NLL of
the variance head on the detached error (the variance head reads detached features, so the
NLL never reaches the mean), plus (``--aux-weight``) the MSE of an auxiliary head that
predicts the instance's normalised parameters (those with a spread; the evaporator's 19): a
direct signal for identifying the plant.
AdamW, linear warmup + cosine decay, gradient clipping; validation and export use an
exponential moving average of the weights (``--ema``).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from plants import registry
from plants.declaration import PlantClass
from training import distributed
from training.export import export, load_checkpoint, set_normalisation, training_summary
from training.model import PRESETS, MetaFilter, ModelConfig
from training.simulate import INPUT_KINDS, ClassPrior, class_prior, resolved, sample_instances

REPO = Path(__file__).resolve().parent.parent


@dataclass
class TrainConfig:
    plant: str = registry.DEFAULT  # the class: a built-in name or a plant-class file
    preset: str = "cpu"  # model preset: paper | cpu | tiny
    n_layer: int = 0  # > 0 overrides the preset
    n_head: int = 0
    d_model: int = 0
    n_ctx: int = 0
    anchor: int = -1  # >= 0 overrides the preset's kept stream prefix (0: none)
    batch_size: int = 32
    iters: int = 10_000
    lr: float = 1e-3
    min_lr: float = 5e-5
    warmup: int = 300
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    target: str = "x"  # x (true state, SPEC 1.7) or x_noiseless (the paper's target)
    inputs: str = "mixture"  # input kind of the training prior (training.simulate.INPUT_KINDS)
    aux_weight: float = 0.0  # > 0: auxiliary head on the normalised parameters, this weight
    ema: float = 0.999  # decay of the weight average used for validation and export (0 = off)
    # A measured state's error is scored in units of the measurement-noise std (sqrt(R),
    # in the state's units), the hidden states' in their class std: in class units the P2
    # error (~1 kPa against a 15 kPa spread) is 100x smaller than X2's and the trunk would
    # never learn to denoise. < 0: the class's noise std (the evaporator: sqrt(2)); > 0: this
    # scale for every measured state; 0 = class std for every state.
    measured_loss_scale: float = -1.0
    pool_size: int = 256  # trajectories per simulated pool
    pool_reuse: float = 2.0  # windows drawn per trajectory before the pool is renewed
    p_start: float = 0.45  # share of windows that start at sample 0
    p_anchor: float = 0.4  # share of anchored windows (prefix, gap, later samples)
    # the rest (0.15) start mid-trajectory, as the paper's sliding window sees them
    val_size: int = 192  # a third each: from sample 0, mid-trajectory, anchored
    val_every: int = 500
    val_seed: int = 1_000_003  # distinct from training streams and from test sets
    seed: int = 0
    threads: int = 2
    device: str = "auto"  # auto | cpu | cuda
    out: str = "~/.cache/evap/run"  # checkpoints (outside the repo)
    resume: bool = False
    # A checkpoint whose weights (its weight average) start this run, which may be deeper:
    # blocks beyond the checkpoint's depth start as the identity (see ``grow_from``).
    init_from: str = ""
    export: str = ""  # write the TorchScript model here at the end ("" = out/meta_filter.pt)
    max_minutes: float = 0.0  # > 0: stop after this wall time (then checkpoint and export)
    stop_at: int = 0  # > 0: stop at this iteration (split a run over sessions; --resume goes on)
    stop_minutes: float = 0.0  # > 0: stop after this wall time, schedule untouched (--resume)
    # cosine: warmup, cosine decay over ``iters`` (or ``max_minutes``). wsd: warmup, then a
    # constant rate (the run can go on over any number of sittings); each sitting's last
    # ``decay_minutes`` of ``stop_minutes`` decay it linearly to min_lr on a branch that is
    # exported, while the checkpoint keeps the constant-rate state a continuation resumes.
    schedule: str = "cosine"
    decay_minutes: float = 0.0
    ckpt_every: int = 500
    progress: bool = True
    extra: dict = field(default_factory=dict)  # free-form notes saved with the model

    def plant_class(self) -> PlantClass:
        return registry.load(self.plant)

    def model_config(self) -> ModelConfig:
        cfg = dataclasses.replace(PRESETS[self.preset])
        for name in ("n_layer", "n_head", "d_model", "n_ctx"):
            if getattr(self, name) > 0:
                setattr(cfg, name, getattr(self, name))
        if self.anchor >= 0:
            cfg.anchor = self.anchor
        pc = self.plant_class()
        cfg.n_aux = len(uncertain(self.prior())) if self.aux_weight > 0 else 0
        if pc.name != "evaporator":  # the evaporator's models keep the presets' fields
            links = pc.direct_measurements()
            cfg.n_u, cfg.n_y, cfg.n_x = pc.nu, pc.ny, pc.nx
            cfg.x_bounds = tuple((v.low, v.high) for v in pc.states)
            cfg.skip_links = tuple((i, j, 1.0 if c > 0 else -1.0) for j, i, c, _ in links)
            cfg.y_skip = bool(links)
            cfg.measured_state = links[0][1] if links else 0
        return cfg

    def prior(self) -> ClassPrior:
        if self.inputs not in INPUT_KINDS:
            raise ValueError(f"unknown input kind {self.inputs!r}: one of {INPUT_KINDS}")
        return class_prior(self.plant, inputs=self.inputs)


def uncertain(prior: ClassPrior) -> torch.Tensor:
    """Indices of the parameters the prior spreads (spread > 0): the auxiliary head's."""
    return torch.nonzero(resolved(prior)["spread"] > 0).flatten()


def normalised_params(params: torch.Tensor, prior: ClassPrior) -> torch.Tensor:
    """(..., n_params) parameters -> the draws of the spread ones' multipliers, rescaled to
    unit variance (..., n_uncertain)."""
    idx = uncertain(prior)
    nominal = torch.tensor(prior.cls.nominal, dtype=params.dtype)[idx]
    spread = resolved(prior)["spread"].to(params.dtype)[idx]
    return (params[..., idx] / nominal - 1.0) / spread * math.sqrt(3.0)


# -- data ----------------------------------------------------------------------------------
class WindowStream:
    """Training windows cut from pools of freshly simulated trajectories."""

    def __init__(self, cfg: TrainConfig, n_ctx: int, anchor: int, gen: torch.Generator):
        self.cfg, self.n_ctx, self.anchor, self.gen = cfg, n_ctx, anchor, gen
        self.traj_len = 2 * n_ctx
        self.pool: dict | None = None
        self.drawn = 0

    def _renew(self) -> None:
        prior = self.cfg.prior()
        d = sample_instances(self.cfg.pool_size, self.traj_len, self.gen, prior)
        self.pool = {"w": torch.cat([d["u"], d["y"]], dim=-1).float(),
                     "x": d[self.cfg.target].float(),
                     "p": normalised_params(d["params"], prior).float()}
        self.drawn = 0

    def next(self, B: int) -> tuple[torch.Tensor, ...]:
        """A batch of raw windows (B, n_ctx, nu + ny), their target states (B, n_ctx, nx),
        the position of each window's gap (B,) (n_ctx: none) and the instances' normalised
        parameters (B, n_uncertain)."""
        if self.pool is None or self.drawn >= self.cfg.pool_reuse * self.cfg.pool_size:
            self._renew()
        self.drawn += B
        idx = torch.randint(0, self.cfg.pool_size, (B,), generator=self.gen)
        kind = torch.rand(B, generator=self.gen)
        is_start = kind < self.cfg.p_start
        is_anchored = (kind >= self.cfg.p_start) & (kind < self.cfg.p_start + self.cfg.p_anchor)
        off = torch.randint(1, self.traj_len - self.n_ctx + 1, (B,), generator=self.gen)
        off[is_start] = 0
        later = None
        if self.anchor > 0 and bool(is_anchored.any()):
            rest = self.n_ctx - self.anchor  # the later run starts after a real gap
            later = torch.randint(self.anchor + 1, self.traj_len - rest + 1, (B,),
                                  generator=self.gen)
        cols, gap_at = window_columns(off, self.n_ctx, self.anchor, is_anchored, later)
        rows = idx[:, None]
        return self.pool["w"][rows, cols], self.pool["x"][rows, cols], gap_at, self.pool["p"][idx]


def window_columns(off: torch.Tensor, n_ctx: int, anchor: int, anchored: torch.Tensor,
                   later: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample indices (B, n_ctx) of each window and its gap position (B,) (n_ctx: none).

    A plain window is ``off .. off + n_ctx - 1``; an anchored one (where ``anchored``, if
    ``later`` is given) is samples ``0 .. anchor - 1``, then ``later .. later + n_ctx - anchor
    - 1``, with its gap at position ``anchor``."""
    B = len(off)
    cols = off[:, None] + torch.arange(n_ctx)
    gap_at = torch.full((B,), n_ctx, dtype=torch.long)
    if later is not None:
        joined = torch.cat([torch.arange(anchor).expand(B, anchor),
                            later[:, None] + torch.arange(n_ctx - anchor)], dim=1)
        cols = torch.where(anchored[:, None], joined, cols)
        gap_at = torch.where(anchored, torch.full_like(gap_at, anchor), gap_at)
    return cols, gap_at


def validation_set(cfg: TrainConfig, n_ctx: int, anchor: int):
    """Fixed windows (raw w, target x, gap_at): from sample 0, from mid-trajectory (offset
    n_ctx), and, for models with an anchor, anchored (prefix, then samples from n_ctx on)."""
    prior = cfg.prior()
    d = sample_instances(cfg.val_size, 2 * n_ctx, torch.Generator().manual_seed(cfg.val_seed),
                         prior)
    w = torch.cat([d["u"], d["y"]], dim=-1).float()
    x = d[cfg.target].float()
    n = cfg.val_size
    kinds = 3 if anchor > 0 else 2
    first, second = n // kinds, 2 * n // kinds
    off = torch.full((n,), n_ctx, dtype=torch.long)
    off[:first] = 0
    later = torch.full((n,), n_ctx) if anchor > 0 else None  # anchored: prefix, then n_ctx..
    cols, gap_at = window_columns(off, n_ctx, anchor, torch.arange(n) >= second, later)
    rows = torch.arange(n)[:, None]
    return w[rows, cols], x[rows, cols], gap_at, normalised_params(d["params"], prior).float()


def measure_normalisation(seed: int = 99, n: int = 512, T: int = 1000,
                          prior: ClassPrior | None = None) -> dict:
    """Normalisation constants of the class, from a fixed pilot set."""
    prior = prior or class_prior()
    d = sample_instances(n, T, torch.Generator().manual_seed(seed), prior)
    u_mean, u_std = d["u"].mean((0, 1)), d["u"].std((0, 1))
    x_mean, x_std = d["x"].mean((0, 1)), d["x"].std((0, 1))
    y_mean, y_std = d["y"].mean((0, 1)).tolist(), d["y"].std((0, 1)).tolist()
    # An output y_j = c x_i + d gets x_i's constants mapped through it, so that the skip
    # connection y_j -> x_i is exact (the evaporator: y = P2 gets P2's).
    for j, i, c, off in prior.cls.direct_measurements():
        y_mean[j] = c * x_mean[i].item() + off
        y_std[j] = abs(c) * x_std[i].item()
    return {"in_mean": u_mean.tolist() + y_mean, "in_std": u_std.tolist() + y_std,
            "x_mean": x_mean.tolist(), "x_std": x_std.tolist()}


# -- loss and schedule -----------------------------------------------------------------------
def state_weights(model: MetaFilter, cfg: TrainConfig) -> torch.Tensor:
    """(n_x,) weights of the normalised squared errors (see ``measured_loss_scale``)."""
    weights = torch.ones_like(model.x_std)
    if cfg.measured_loss_scale == 0:
        return weights
    pc = cfg.plant_class()
    for j, i, c, _ in pc.direct_measurements():
        scale = cfg.measured_loss_scale if cfg.measured_loss_scale > 0 else pc.R[j] ** 0.5 / abs(c)
        weights[i] = (model.x_std[i] / scale) ** 2
    return weights


def losses(model: MetaFilter, w: torch.Tensor, x: torch.Tensor, weights: torch.Tensor,
           gap_at: torch.Tensor | None = None, params: torch.Tensor | None = None,
           aux_weight: float = 0.0):
    """(total, mse, nll, aux, normalised mean) for raw windows w, target states x, the
    windows' gap positions and the instances' normalised parameters (B, 19).

    mse is weighted per state by ``weights`` (n_x,); the NLL is not (it only fits the
    variance head, whose own scale absorbs any weight); aux is the parameter head's MSE
    (0 without one), weighted by ``aux_weight`` in the total."""
    z = model.normalise(w)
    x_n = (x - model.x_mean) / model.x_std
    mean, log_var, p_hat = model.forward_train(z, gap_at)
    mse = ((mean - x_n).pow(2) * weights).mean()
    err2 = (mean.detach() - x_n).pow(2)
    nll = 0.5 * (log_var + err2 * torch.exp(-log_var)).mean()
    aux = torch.zeros(())
    if p_hat is not None and params is not None:
        aux = (p_hat - params[:, None, :]).pow(2).mean()
    return mse + nll + aux_weight * aux, mse, nll, aux, mean


def learning_rate(cfg: TrainConfig, it: int, time_frac: float = 0.0,
                  decay_frac: float | None = None) -> float:
    """Linear warmup, then cosine decay to ``min_lr``; with ``schedule`` wsd a constant rate
    that decays linearly to ``min_lr`` as ``decay_frac`` (share of the decay branch done)
    goes from 0 to 1.

    The decay follows whichever runs out first, iterations or the ``max_minutes`` budget
    (``time_frac`` is the share of it used), so a run cut by its wall-time budget still ends
    annealed, however busy the machine was.
    """
    if it < cfg.warmup:
        return cfg.lr * (it + 1) / cfg.warmup
    if cfg.schedule == "wsd":
        f = 0.0 if decay_frac is None else min(1.0, decay_frac)
        return cfg.lr + (cfg.min_lr - cfg.lr) * f
    progress = max((it - cfg.warmup) / max(1, cfg.iters - cfg.warmup), time_frac)
    progress = min(1.0, progress)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * progress))


class StepLosses(torch.nn.Module):
    """:func:`losses` of ``model`` as a module's forward: what DistributedDataParallel wraps
    (it averages the gradients of what its forward computed)."""

    def __init__(self, model: MetaFilter, weights: torch.Tensor, aux_weight: float):
        super().__init__()
        self.model, self.aux_weight = model, aux_weight
        self.register_buffer("weights", weights, persistent=False)

    def forward(self, w, x, gap_at, params):
        return losses(self.model, w, x, self.weights, gap_at, params, self.aux_weight)


@torch.no_grad()
def evaluate_val(model: MetaFilter, val: tuple, device, weights: torch.Tensor,
                 aux_weight: float = 0.0) -> dict:
    """Losses and raw RMSE per state on the fixed validation windows ``val`` (w, x, gap_at,
    params); with an auxiliary head also its MSE, and the RMSE over the first and the last
    half of the window positions (the late half is where identification must pay)."""
    was_training = model.training
    model.eval()
    tot, mse, nll, aux = 0.0, 0.0, 0.0, 0.0
    sq = torch.zeros(2, val[1].shape[-1])
    n = 0
    for i in range(0, len(val[0]), 32):
        wb, xb, gb, pb = (a[i:i + 32].to(device) for a in val)
        t, m, l_, a, mean = losses(model, wb, xb, weights, gb, pb, aux_weight)
        x_hat = mean * model.x_std + model.x_mean  # raw units, from the same forward pass
        b, half = len(wb), wb.shape[1] // 2
        tot, mse, nll, aux = tot + t.item() * b, mse + m.item() * b, nll + l_.item() * b, \
            aux + a.item() * b
        e2 = (x_hat - xb).pow(2)
        sq += torch.stack([e2[:, :half].mean(dim=(0, 1)), e2[:, half:].mean(dim=(0, 1))]).cpu() * b
        n += b
    model.train(was_training)
    out = {"loss": tot / n, "mse": mse / n, "nll": nll / n,
           "rmse": (sq.mean(0) / n).sqrt().tolist(),
           "rmse_early": (sq[0] / n).sqrt().tolist(), "rmse_late": (sq[1] / n).sqrt().tolist()}
    if aux_weight > 0:
        out["aux"] = aux / n
    return out


@torch.no_grad()
def update_ema(ema: MetaFilter, model: MetaFilter, decay: float) -> None:
    for pe, p in zip(ema.parameters(), model.parameters(), strict=True):
        pe.lerp_(p, 1.0 - decay)


# -- checkpoints (one place each) -------------------------------------------------------------
def save_checkpoint(path: Path, model, opt, cfg: TrainConfig, it: int, gen, history, elapsed,
                    ema: MetaFilter | None = None):
    """The run's one checkpoint (replaced each time) and, beside it, its history as JSON."""
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(),
                "ema": None if ema is None else ema.state_dict(),
                "cfg": dataclasses.asdict(cfg), "model_cfg": cfg.model_config().to_dict(),
                "iter": it, "gen": gen.get_state(), "history": history, "elapsed": elapsed}, tmp)
    tmp.replace(path)
    (path.parent / "history.json").write_text(json.dumps(
        {"iter": it, "elapsed_s": round(elapsed, 1), "train_config": dataclasses.asdict(cfg),
         "history": history}, indent=1))


def grow_from(model: MetaFilter, state: dict) -> list[str]:
    """Load a shallower (or equal) model's weights into ``model``: every tensor of the same
    name and shape is copied; the blocks the source lacks keep their initialisation but with
    zero output projections (attention and MLP), so each is the identity on the residual
    stream and the grown model computes exactly the source's function at the start. Returns
    the names that did not come from ``state``."""
    own = model.state_dict()
    depth = len({n.split(".")[1] for n in state if n.startswith("blocks.")})
    missing = []
    with torch.no_grad():
        for name, t in own.items():
            if name in state and state[name].shape == t.shape:
                t.copy_(state[name])
            elif name.startswith("blocks.") and int(name.split(".")[1]) >= depth:
                missing.append(name)
                if name.endswith(("attn.proj.weight", "attn.proj.bias",
                                  "mlp.proj.weight", "mlp.proj.bias")):
                    t.zero_()
            else:
                raise ValueError(f"--init-from: {name} {tuple(t.shape)} is not in the "
                                 "checkpoint with that shape (only depth may grow)")
    extra = [n for n in state if n not in own]
    if extra:
        raise ValueError(f"--init-from: the checkpoint has weights this model lacks: {extra[:3]}")
    return missing


# -- the loop ---------------------------------------------------------------------------------
def train(cfg: TrainConfig) -> dict:
    """Train, checkpoint, export; returns the training summary (also saved in the model)."""
    torch.set_num_threads(cfg.threads)
    device = torch.device("cuda" if cfg.device == "auto" and torch.cuda.is_available()
                          else ("cpu" if cfg.device == "auto" else cfg.device))
    world = distributed.join(device)  # one process unless started by torchrun
    device = distributed.device_of(world, device)
    mine = distributed.rows(world, cfg.batch_size)
    out = Path(os.path.expanduser(cfg.out))
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "ckpt.pt"
    mcfg = cfg.model_config()
    torch.manual_seed(cfg.seed)
    model = MetaFilter(mcfg)
    set_normalisation(model, measure_normalisation(prior=cfg.prior()))
    model.to(device)
    ema = copy.deepcopy(model) if cfg.ema > 0 else None
    decay = [p for p in model.parameters() if p.dim() >= 2]
    no_decay = [p for p in model.parameters() if p.dim() < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr,
                            betas=(0.9, 0.95))
    gen = torch.Generator().manual_seed(cfg.seed)
    start_it, history, elapsed0 = 0, [], 0.0
    if cfg.init_from and not (cfg.resume and ckpt_path.exists()):
        src = load_checkpoint(cfg.init_from)
        grow_from(model, src["ema"] if src.get("ema") is not None else src["model"])
        if ema is not None:
            ema.load_state_dict(model.state_dict())
    if cfg.resume and ckpt_path.exists():
        ck = load_checkpoint(ckpt_path)
        model.load_state_dict(ck["model"])
        if ema is not None:
            ema.load_state_dict(ck["ema"] if ck.get("ema") is not None else ck["model"])
        opt.load_state_dict(ck["opt"])
        gen.set_state(ck["gen"])
        start_it, history, elapsed0 = ck["iter"], ck["history"], ck["elapsed"]
    stream = WindowStream(cfg, mcfg.n_ctx, mcfg.anchor, gen)
    val = validation_set(cfg, mcfg.n_ctx, mcfg.anchor)
    weights = state_weights(model, cfg).to(device)
    step_losses = StepLosses(model, weights, cfg.aux_weight)
    if world.distributed:  # gradients averaged over the processes in backward
        step_losses = torch.nn.parallel.DistributedDataParallel(
            step_losses, device_ids=[device.index] if device.type == "cuda" else None)
    autocast = device.type == "cuda"
    t0 = distributed.agreed_time(world, time.time())
    deadline = t0 + cfg.max_minutes * 60 if cfg.max_minutes > 0 else math.inf
    stop_time = t0 + cfg.stop_minutes * 60 if cfg.stop_minutes > 0 else math.inf
    decay_s = cfg.decay_minutes * 60 if cfg.schedule == "wsd" else 0.0
    decay_at = stop_time - decay_s if decay_s > 0 else math.inf
    decay_t0: float | None = None  # when the decay branch started
    decay_it = None
    bar = tqdm(range(start_it, cfg.iters), initial=start_it, total=cfg.iters,
               disable=not (cfg.progress and world.main), dynamic_ncols=True)
    say = tqdm.write if world.main else (lambda _: None)
    it = start_it
    model.train()
    for it in bar:
        now = distributed.agreed_time(world, time.time())
        if decay_t0 is None and now >= decay_at:
            # The constant-rate state is the run's checkpoint: a continuation resumes from
            # here; the decayed branch that follows is only exported.
            if world.main:
                save_checkpoint(ckpt_path, model, opt, cfg, it, gen, history,
                                elapsed0 + now - t0, ema)
            stream.pool = None
            decay_t0, decay_it = now, it
            say(json.dumps({"iter": it, "decay": f"to {cfg.min_lr} over "
                                   f"{cfg.decay_minutes} min; checkpoint kept at {it}"}))
        time_frac = (now - t0) / (deadline - t0) if deadline < math.inf else 0.0
        decay_frac = None if decay_t0 is None else (now - decay_t0) / decay_s
        lr = learning_rate(cfg, it, time_frac, decay_frac)
        for group in opt.param_groups:
            group["lr"] = lr
        # every process draws the whole batch (the same stream) and trains on its rows
        w, x, gap_at, params = (a[mine].to(device) for a in stream.next(cfg.batch_size))
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
            loss, mse, _, _, _ = step_losses(w, x, gap_at, params)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        if ema is not None:  # the average warms up with the run (short runs stay usable)
            update_ema(ema, model, min(cfg.ema, (it + 1) / (it + 10)))
        bar.set_postfix(loss=f"{loss.item():.4f}", mse=f"{mse.item():.4f}", lr=f"{lr:.1e}")
        now = distributed.agreed_time(world, time.time())
        last = (it + 1 == cfg.iters or it + 1 == cfg.stop_at or now > deadline
                or now > stop_time)
        # the exported weights: the decayed branch itself, else the weight average
        final = model if decay_t0 is not None else (ema or model)
        if world.main and ((it + 1) % cfg.val_every == 0 or last):
            scores = evaluate_val(final, val, device, weights, cfg.aux_weight)
            history.append({"iter": it + 1, "time_s": elapsed0 + now - t0, **scores})
            say(json.dumps(history[-1]))
        if decay_t0 is None and ((it + 1) % cfg.ckpt_every == 0 or last):
            if world.main:
                save_checkpoint(ckpt_path, model, opt, cfg, it + 1, gen, history,
                                elapsed0 + time.time() - t0, ema)
            stream.pool = None  # renew after a checkpoint, so that a resumed run is identical
        if last:
            break
    bar.close()
    final = model if decay_t0 is not None else (ema or model)
    summary = training_summary(dataclasses.asdict(cfg), final, it + 1,
                               elapsed0 + time.time() - t0, history, device)
    if decay_it is not None:
        summary["weights"] = f"decayed branch from the checkpoint at iteration {decay_it}"
    path = Path(cfg.export) if cfg.export else out / "meta_filter.pt"
    if world.main:
        export(final, mcfg, path, summary)
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        say(f"exported {path}")
    distributed.leave(world)
    return summary


def _parser(defaults: bool = True) -> argparse.ArgumentParser:
    """The command line; with ``defaults=False`` an option left out is absent from the
    result (what ``--resume`` needs to tell given options from the run's own)."""
    p = argparse.ArgumentParser(
        prog="python -m training.train", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(TrainConfig):
        if f.name == "extra":
            continue
        default = f.default if defaults else argparse.SUPPRESS
        flag = "--" + f.name.replace("_", "-")
        if isinstance(f.default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default)
        elif f.name == "preset":
            p.add_argument(flag, choices=sorted(PRESETS), default=default, help="model preset")
        elif f.name == "schedule":
            p.add_argument(flag, choices=("cosine", "wsd"), default=default,
                           help="learning-rate schedule (default: cosine; see above)")
        elif f.name == "inputs":
            p.add_argument(flag, choices=INPUT_KINDS, default=default,
                           help=f"input kind of the training prior (default: {f.default})")
        else:
            p.add_argument(flag, type=type(f.default), default=default,
                           help=f"default: {f.default}")
    return p


def parse_args(argv=None) -> TrainConfig:
    p = _parser()
    args = vars(p.parse_args(argv))
    if args["resume"]:  # a continuation takes its run's config; only the stops are new
        ckpt = Path(os.path.expanduser(args["out"])) / "ckpt.pt"
        if not ckpt.exists():
            p.error(f"--resume: no checkpoint at {ckpt}")
        saved = load_checkpoint(ckpt)["cfg"]
        # Given: on the command line, even at its default (``--decay-minutes 0`` turns the
        # decay of a run that had one off); an option left out keeps the run's value.
        given = vars(_parser(defaults=False).parse_args(argv))
        keep = {"iters", "stop_at", "stop_minutes", "decay_minutes", "max_minutes",
                "progress", "export", "threads"}
        args = {**saved, **{k: v for k, v in given.items() if k in keep}, "resume": True}
        args.pop("extra", None)
    try:
        return TrainConfig(**args)
    except TypeError as e:
        p.error(str(e))


if __name__ == "__main__":
    train(parse_args())
