"""Train the meta-filter on an endless stream of simulated instances of the class.

    python -m training.train --preset cpu --iters 12000 --out ~/.cache/evap/cpu \\
        --export models/meta_filter.pt

Batches are simulated on the fly (no fixed training set): a pool of trajectories twice as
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
NLL never reaches the mean). AdamW, linear warmup + cosine decay, gradient clipping.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from training.export import export, set_normalisation
from training.model import PRESETS, MetaFilter, ModelConfig, count_parameters
from training.simulate import sample_instances

REPO = Path(__file__).resolve().parent.parent


@dataclass
class TrainConfig:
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
    # The measured state's error is scored in units of the measurement-noise std (sqrt(R)),
    # the hidden state's in its class std: in class units the P2 error (~1 kPa against a
    # 15 kPa spread) is 100x smaller than X2's and the trunk would never learn to denoise.
    measured_loss_scale: float = 2.0**0.5  # 0 = class std for every state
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
    export: str = ""  # write the TorchScript model here at the end ("" = out/meta_filter.pt)
    max_minutes: float = 0.0  # > 0: stop after this wall time (then checkpoint and export)
    stop_at: int = 0  # > 0: stop at this iteration (split a run over sessions; --resume goes on)
    ckpt_every: int = 500
    progress: bool = True
    extra: dict = field(default_factory=dict)  # free-form notes saved with the model

    def model_config(self) -> ModelConfig:
        cfg = dataclasses.replace(PRESETS[self.preset])
        for name in ("n_layer", "n_head", "d_model", "n_ctx"):
            if getattr(self, name) > 0:
                setattr(cfg, name, getattr(self, name))
        if self.anchor >= 0:
            cfg.anchor = self.anchor
        return cfg


# -- data ----------------------------------------------------------------------------------
class WindowStream:
    """Training windows cut from pools of freshly simulated trajectories."""

    def __init__(self, cfg: TrainConfig, n_ctx: int, anchor: int, gen: torch.Generator):
        self.cfg, self.n_ctx, self.anchor, self.gen = cfg, n_ctx, anchor, gen
        self.traj_len = 2 * n_ctx
        self.pool: dict | None = None
        self.drawn = 0

    def _renew(self) -> None:
        d = sample_instances(self.cfg.pool_size, self.traj_len, self.gen)
        self.pool = {"w": torch.cat([d["u"], d["y"]], dim=-1).float(),
                     "x": d[self.cfg.target].float()}
        self.drawn = 0

    def next(self, B: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A batch of raw windows (B, n_ctx, 3), their target states (B, n_ctx, 2) and the
        position of each window's gap (B,) (n_ctx: none)."""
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
        return self.pool["w"][rows, cols], self.pool["x"][rows, cols], gap_at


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
    d = sample_instances(cfg.val_size, 2 * n_ctx, torch.Generator().manual_seed(cfg.val_seed))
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
    return w[rows, cols], x[rows, cols], gap_at


def measure_normalisation(seed: int = 99, n: int = 512, T: int = 1000) -> dict:
    """Normalisation constants of the class, from a fixed pilot set."""
    d = sample_instances(n, T, torch.Generator().manual_seed(seed))
    u_mean, u_std = d["u"].mean((0, 1)), d["u"].std((0, 1))
    x_mean, x_std = d["x"].mean((0, 1)), d["x"].std((0, 1))
    # y measures P2: give it P2's constants, so the skip connection y -> P2 is exact.
    return {"in_mean": u_mean.tolist() + [x_mean[1].item()],
            "in_std": u_std.tolist() + [x_std[1].item()],
            "x_mean": x_mean.tolist(), "x_std": x_std.tolist()}


# -- loss and schedule -----------------------------------------------------------------------
def state_weights(model: MetaFilter, cfg: TrainConfig) -> torch.Tensor:
    """(n_x,) weights of the normalised squared errors (see ``measured_loss_scale``)."""
    weights = torch.ones_like(model.x_std)
    measured = int(model.skip.sum(dim=1).argmax()) if model.skip.any() else 1
    if cfg.measured_loss_scale > 0:
        weights[measured] = (model.x_std[measured] / cfg.measured_loss_scale) ** 2
    return weights


def losses(model: MetaFilter, w: torch.Tensor, x: torch.Tensor, weights: torch.Tensor,
           gap_at: torch.Tensor | None = None):
    """(total, mse, nll, normalised mean) for raw windows w, target states x and the windows'
    gap positions.

    mse is weighted per state by ``weights`` (n_x,); the NLL is not (it only fits the
    variance head, whose own scale absorbs any weight)."""
    z = model.normalise(w)
    x_n = (x - model.x_mean) / model.x_std
    mean, log_var = model.forward_normalised(z, gap_at)
    mse = ((mean - x_n).pow(2) * weights).mean()
    err2 = (mean.detach() - x_n).pow(2)
    nll = 0.5 * (log_var + err2 * torch.exp(-log_var)).mean()
    return mse + nll, mse, nll, mean


def learning_rate(cfg: TrainConfig, it: int, time_frac: float = 0.0) -> float:
    """Linear warmup, then cosine decay to ``min_lr``.

    The decay follows whichever runs out first, iterations or the ``max_minutes`` budget
    (``time_frac`` is the share of it used), so a run cut by its wall-time budget still ends
    annealed, however busy the machine was.
    """
    if it < cfg.warmup:
        return cfg.lr * (it + 1) / cfg.warmup
    progress = max((it - cfg.warmup) / max(1, cfg.iters - cfg.warmup), time_frac)
    progress = min(1.0, progress)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * progress))


@torch.no_grad()
def evaluate_val(model: MetaFilter, w: torch.Tensor, x: torch.Tensor, gap_at: torch.Tensor,
                 device, weights: torch.Tensor) -> dict:
    model.eval()
    tot, mse, nll, sq = 0.0, 0.0, 0.0, torch.zeros(x.shape[-1])
    n = 0
    for i in range(0, len(w), 32):
        wb, xb, gb = w[i:i + 32].to(device), x[i:i + 32].to(device), gap_at[i:i + 32].to(device)
        t, m, l_, mean = losses(model, wb, xb, weights, gb)
        x_hat = mean * model.x_std + model.x_mean  # raw units, from the same forward pass
        b = len(wb)
        tot, mse, nll = tot + t.item() * b, mse + m.item() * b, nll + l_.item() * b
        sq += (x_hat - xb).pow(2).mean(dim=(0, 1)).cpu() * b
        n += b
    model.train()
    return {"loss": tot / n, "mse": mse / n, "nll": nll / n,
            "rmse": (sq / n).sqrt().tolist()}


# -- checkpoints (one place each) -------------------------------------------------------------
def save_checkpoint(path: Path, model, opt, cfg: TrainConfig, it: int, gen, history, elapsed):
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(),
                "cfg": dataclasses.asdict(cfg), "model_cfg": cfg.model_config().to_dict(),
                "iter": it, "gen": gen.get_state(), "history": history, "elapsed": elapsed}, tmp)
    tmp.replace(path)


def load_checkpoint(path: Path) -> dict:
    # weights_only: a checkpoint is plain tensors and containers, never arbitrary objects.
    return torch.load(path, map_location="cpu", weights_only=True)


# -- the loop ---------------------------------------------------------------------------------
def train(cfg: TrainConfig) -> dict:
    """Train, checkpoint, export; returns the training summary (also saved in the model)."""
    torch.set_num_threads(cfg.threads)
    device = torch.device("cuda" if cfg.device == "auto" and torch.cuda.is_available()
                          else ("cpu" if cfg.device == "auto" else cfg.device))
    out = Path(os.path.expanduser(cfg.out))
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "ckpt.pt"
    mcfg = cfg.model_config()
    torch.manual_seed(cfg.seed)
    model = MetaFilter(mcfg)
    set_normalisation(model, measure_normalisation())
    model.to(device)
    decay = [p for p in model.parameters() if p.dim() >= 2]
    no_decay = [p for p in model.parameters() if p.dim() < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr,
                            betas=(0.9, 0.95))
    gen = torch.Generator().manual_seed(cfg.seed)
    start_it, history, elapsed0 = 0, [], 0.0
    if cfg.resume and ckpt_path.exists():
        ck = load_checkpoint(ckpt_path)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        gen.set_state(ck["gen"])
        start_it, history, elapsed0 = ck["iter"], ck["history"], ck["elapsed"]
    stream = WindowStream(cfg, mcfg.n_ctx, mcfg.anchor, gen)
    w_val, x_val, gap_val = validation_set(cfg, mcfg.n_ctx, mcfg.anchor)
    weights = state_weights(model, cfg).to(device)
    autocast = device.type == "cuda"
    t0 = time.time()
    deadline = t0 + cfg.max_minutes * 60 if cfg.max_minutes > 0 else math.inf
    bar = tqdm(range(start_it, cfg.iters), initial=start_it, total=cfg.iters,
               disable=not cfg.progress, dynamic_ncols=True)
    it = start_it
    model.train()
    for it in bar:
        time_frac = (time.time() - t0) / (deadline - t0) if deadline < math.inf else 0.0
        lr = learning_rate(cfg, it, time_frac)
        for group in opt.param_groups:
            group["lr"] = lr
        w, x, gap_at = stream.next(cfg.batch_size)
        w, x, gap_at = w.to(device), x.to(device), gap_at.to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
            loss, mse, _, _ = losses(model, w, x, weights, gap_at)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        bar.set_postfix(loss=f"{loss.item():.4f}", mse=f"{mse.item():.4f}", lr=f"{lr:.1e}")
        last = it + 1 == cfg.iters or it + 1 == cfg.stop_at or time.time() > deadline
        if (it + 1) % cfg.val_every == 0 or last:
            val = evaluate_val(model, w_val, x_val, gap_val, device, weights)
            history.append({"iter": it + 1, "time_s": elapsed0 + time.time() - t0, **val})
            tqdm.write(json.dumps(history[-1]))
        if (it + 1) % cfg.ckpt_every == 0 or last:
            save_checkpoint(ckpt_path, model, opt, cfg, it + 1, gen, history,
                            elapsed0 + time.time() - t0)
            stream.pool = None  # renew after a checkpoint, so that a resumed run is identical
        if last:
            break
    bar.close()
    summary = training_summary(cfg, model, it + 1, elapsed0 + time.time() - t0, history, device)
    path = Path(cfg.export) if cfg.export else out / "meta_filter.pt"
    export(model, mcfg, path, summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    tqdm.write(f"exported {path}")
    return summary


def training_summary(cfg: TrainConfig, model: MetaFilter, iters: int, wall_time_s: float,
                     history: list, device) -> dict:
    """What the exported model says about its training (``meta.json["training"]``)."""
    return {
        "preset": cfg.preset, "iters": iters, "batch_size": cfg.batch_size,
        "wall_time_s": round(wall_time_s, 1), "device": str(device),
        "threads": cfg.threads, "n_params": count_parameters(model), "target": cfg.target,
        "seed": cfg.seed, "val_seed": cfg.val_seed,
        "final_val": history[-1] if history else None, "history": history,
        "train_config": dataclasses.asdict(cfg), "torch": torch.__version__,
    }


def export_checkpoint(ckpt: str | os.PathLike, path: str | os.PathLike) -> dict:
    """Export the model of a checkpoint (e.g. of an interrupted run) with its summary."""
    ck = load_checkpoint(Path(os.path.expanduser(str(ckpt))))
    cfg = TrainConfig(**ck["cfg"])
    # The model's own config when the checkpoint has it (presets may change between versions).
    mcfg = ModelConfig(**ck["model_cfg"]) if "model_cfg" in ck else cfg.model_config()
    model = MetaFilter(mcfg)
    model.load_state_dict(ck["model"])
    summary = training_summary(cfg, model, ck["iter"], ck["elapsed"], ck["history"],
                               ck["cfg"]["device"])
    export(model, mcfg, path, summary)
    return summary


def parse_args(argv=None) -> TrainConfig:
    p = argparse.ArgumentParser(
        prog="python -m training.train", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(TrainConfig):
        if f.name == "extra":
            continue
        default = f.default
        flag = "--" + f.name.replace("_", "-")
        if isinstance(default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default)
        elif f.name == "preset":
            p.add_argument(flag, choices=sorted(PRESETS), default=default, help="model preset")
        else:
            p.add_argument(flag, type=type(default), default=default, help=f"default: {default}")
    args = vars(p.parse_args(argv))
    return TrainConfig(**args)


if __name__ == "__main__":
    train(parse_args())
