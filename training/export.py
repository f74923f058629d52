"""TorchScript export of the meta-filter, with its metadata as JSON inside the file (SPEC 4).

The exported file needs nothing but ``torch.jit.load``: methods ``forward(w, gap_at)``,
``new_cache(n, bf16)``, ``prefill(w, cache, slots, gap_at)``, ``extend(w, cache, slots,
start, after_gap)`` and ``step(w, cache, slots, pos, after_gap)`` (see
:mod:`training.model`; the gap and bf16 arguments are optional), all on *raw*
``(u1, u2, y)`` samples, and ``meta.json`` with the
configuration, normalisation constants, names, window scheme and training summary, and the
plant class it serves (``plant``: name, fingerprint, names, units and ranges).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path

import torch

from plants import registry
from plants.declaration import PlantClass
from training.model import PRESETS, MetaFilter, ModelConfig, count_parameters
from training.simulate import (
    DEFAULT_PRIOR,
    MIXTURE_SLOW_AMPLITUDE,
    MIXTURE_SLOW_HOLD,
    ClassPrior,
    class_prior,
)


def window_scheme(cfg: ModelConfig) -> str:
    """The streaming window of filters.meta, in words, for ``meta.json``."""
    keep = (cfg.n_ctx - cfg.anchor) // 2
    if cfg.anchor == 0:
        return ("re-anchored KV cache: samples 0..k while k < n_ctx; when the cache is full the "
                f"last {keep} samples are re-encoded at positions 0..{keep - 1} and streaming "
                f"continues, so the window holds between {keep} and {cfg.n_ctx} of the latest "
                "samples")
    return (f"anchored KV cache: samples 0..k while k < n_ctx = {cfg.n_ctx}; when the cache is "
            f"full the window is rebuilt as the stream's first {cfg.anchor} samples, then (gap "
            f"embedding on, forward(w, gap_at={cfg.anchor})) the latest {keep} samples, "
            f"encoded in one pass after the first {cfg.anchor}, whose cached keys and values "
            "are kept (extend), and streaming continues; so a long stream's window is its "
            f"first {cfg.anchor} samples and between {keep} and {cfg.n_ctx - cfg.anchor} of its "
            "latest")


def input_prior_record(prior: ClassPrior) -> dict:
    """The training input prior, for ``meta.json``: its class, kind, options (amplitudes and
    bands as fractions of the class's ``u_amplitude``, ``amplitude_units``) and mixture."""
    rec = dataclasses.asdict(prior)
    rec["plant"] = prior.cls.name
    rec["amplitude_units"] = "fraction of u_amplitude"
    rec["u_amplitude"] = list(prior.cls.u_amplitude)
    if prior.inputs == "mixture":
        rec["mixture_slow_prbs"] = {"amplitude": list(MIXTURE_SLOW_AMPLITUDE),
                                    "hold": list(MIXTURE_SLOW_HOLD)}
    return rec


def input_support(prior: dict | None, pc: PlantClass | None = None) -> dict:
    """The input range a prior covers, per channel: u_s +/- its widest level (every kind's
    levels lie in u_s +/- band, the PRBS's at u_s +/- amplitude). A record without
    ``amplitude_units`` (models before plant classes) gives them in the inputs' units."""
    pc = pc or registry.load(registry.DEFAULT)
    prior = prior or input_prior_record(DEFAULT_PRIOR)
    half = prior["prbs_amplitude"] if prior["inputs"] == "prbs" else max(
        prior["band"], prior["prbs_amplitude"])
    relative = "amplitude_units" in prior
    halves = [half * a if relative else half for a in pc.u_amplitude]
    return {"u_low": [u - h for u, h in zip(pc.u_s, halves, strict=True)],
            "u_high": [u + h for u, h in zip(pc.u_s, halves, strict=True)]}


def plant_record(pc: PlantClass) -> dict:
    """The class a model serves, for ``meta.json``: the service refuses a model whose class
    it does not have or whose fingerprint differs from its declaration's."""
    var = lambda vs: [{"name": v.name, "unit": v.unit, "low": v.low, "high": v.high}  # noqa: E731
                      for v in vs]
    return {"name": pc.name, "fingerprint": pc.fingerprint, "Ts": pc.Ts,
            "states": var(pc.states), "inputs": var(pc.inputs), "outputs": var(pc.outputs),
            "u_s": list(pc.u_s), "u_amplitude": list(pc.u_amplitude)}


def model_class(summary: dict | None) -> PlantClass:
    """The class of a model from its training summary (the evaporator before classes)."""
    cfg = (summary or {}).get("train_config") or {}
    return registry.load(cfg.get("plant", registry.DEFAULT))


def build_meta(model: MetaFilter, cfg: ModelConfig, summary: dict | None = None,
               pc: PlantClass | None = None) -> dict:
    prior = (summary or {}).get("input_prior")
    pc = pc or model_class(summary)
    return {
        "format": "evap-metafilter/1",
        "plant": plant_record(pc),
        "config": cfg.to_dict(),
        "n_ctx": cfg.n_ctx,
        "input_names": list(pc.input_names) + ["y_" + n for n in pc.output_names],
        "state_names": list(pc.state_names),
        "normalisation": {
            "in_mean": model.in_mean.tolist(), "in_std": model.in_std.tolist(),
            "x_mean": model.x_mean.tolist(), "x_std": model.x_std.tolist(),
        },
        "io": (f"forward(w: (B,T,{pc.nu + pc.ny}) raw {','.join(pc.input_names)},"
               f"{','.join('y_' + n for n in pc.output_names)}) -> (x_hat (B,T,{pc.nx}), "
               f"x_std (B,T,{pc.nx})) raw units"),
        "window_scheme": window_scheme(cfg),
        # What the model was trained on: inputs outside this range are flagged by the service.
        "input_support": input_support(prior, pc),
        "input_prior": prior,
        "physical_range": cfg.x_bounds,
        "training": summary or {},
    }


def export(model: MetaFilter, cfg: ModelConfig, path: str | os.PathLike,
           summary: dict | None = None, pc: PlantClass | None = None) -> Path:
    """Script ``model`` (on the CPU, eval mode) and write it atomically to ``path``; its
    class is ``pc`` (default: the one its training summary names, else the evaporator)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.to("cpu").eval()
    scripted = torch.jit.script(model)
    meta = json.dumps(build_meta(model, cfg, summary, pc), indent=1)
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as f:
        tmp = Path(f.name)
    torch.jit.save(scripted, str(tmp), _extra_files={"meta.json": meta})
    tmp.chmod(0o644)  # NamedTemporaryFile makes it private; the model is meant to be read
    tmp.replace(path)
    return path


def export_untrained(path: str | os.PathLike, preset: str = "tiny", seed: int = 0,
                     **overrides) -> Path:
    """An untrained model with the class's normalisation: for tests of the plumbing only.
    ``overrides`` replace fields of the preset's config (e.g. ``anchor=0``)."""
    torch.manual_seed(seed)
    cfg = dataclasses.replace(PRESETS[preset], **overrides)
    model = MetaFilter(cfg)
    set_normalisation(model, default_normalisation())
    randomise_state_head(model, seed)
    return export(model, cfg, path, {"untrained": True, "seed": seed})


def randomise_state_head(model: MetaFilter, seed: int) -> None:
    """Give the zero-initialised state head random weights, so outputs depend on the input."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        model.head.weight.copy_(torch.randn(model.head.weight.shape, generator=g) * 0.1)


def default_normalisation() -> dict:
    """Class-level constants: inputs around u_s scaled by the PRBS amplitude; the state by its
    mean and spread over the class (measured on 512 x 1000 samples, seed 99, see
    ``training.train.measure_normalisation``). y shares the scale of P2, which it measures."""
    x_mean, x_std = [27.7, 47.5], [16.4, 15.2]
    u_s = registry.builtin("evaporator").u_s
    return {"in_mean": list(u_s) + [x_mean[1]], "in_std": [20.0, 20.0, x_std[1]],
            "x_mean": x_mean, "x_std": x_std}


def set_normalisation(model: MetaFilter, norm: dict) -> None:
    with torch.no_grad():
        for key in ("in_mean", "in_std", "x_mean", "x_std"):
            getattr(model, key).copy_(torch.tensor(norm[key], dtype=torch.float32))
    model.set_links()  # the physical links have slope 1 at the class mean


def load_checkpoint(path: str | os.PathLike) -> dict:
    # weights_only: a checkpoint is plain tensors and containers, never arbitrary objects.
    return torch.load(Path(os.path.expanduser(str(path))), map_location="cpu", weights_only=True)


def training_summary(cfg: dict, model: MetaFilter, iters: int, wall_time_s: float,
                     history: list, device) -> dict:
    """What the exported model says about its training (``meta.json["training"]``); cfg is
    the run's ``TrainConfig`` as a dict."""
    return {
        "preset": cfg["preset"], "iters": iters, "batch_size": cfg["batch_size"],
        "wall_time_s": round(wall_time_s, 1), "device": str(device),
        "threads": cfg["threads"], "n_params": count_parameters(model), "target": cfg["target"],
        "seed": cfg["seed"], "val_seed": cfg["val_seed"],
        "final_val": history[-1] if history else None, "history": history,
        "train_config": cfg, "torch": torch.__version__,
        "weights": "ema" if cfg.get("ema", 0) > 0 else "last",
        "input_prior": input_prior_record(class_prior(cfg.get("plant", registry.DEFAULT),
                                                      inputs=cfg.get("inputs", "prbs"))),
    }


def export_checkpoint(ckpt: str | os.PathLike, path: str | os.PathLike) -> dict:
    """Export the model of a checkpoint (e.g. of an interrupted run) with its summary: the
    weight average when the run kept one, else the last weights."""
    ck = load_checkpoint(ckpt)
    cfg = ModelConfig(**ck["model_cfg"])  # the config it was trained with
    model = MetaFilter(cfg)
    model.load_state_dict(ck["ema"] if ck.get("ema") is not None else ck["model"])
    summary = training_summary(ck["cfg"], model, ck["iter"], ck["elapsed"], ck["history"],
                               ck["cfg"]["device"])
    export(model, cfg, path, summary)
    return summary


def reexport(src: str | os.PathLike, path: str | os.PathLike) -> dict:
    """Export an exported model's weights again with today's code (its config, normalisation
    and training summary kept): after a change to the streaming methods, a shipped model
    whose run has no checkpoint of those exact weights (a decayed branch) gets the new code."""
    extra = {"meta.json": ""}
    scripted = torch.jit.load(str(src), map_location="cpu", _extra_files=extra)
    meta = json.loads(extra["meta.json"])
    cfg = ModelConfig(**meta["config"])
    model = MetaFilter(cfg)
    # A scripted module's state dict also holds the buffers kept out of checkpoints (the
    # streaming GELU's constants): today's model makes its own.
    own = set(model.state_dict())
    transient = {name for name, _ in model.named_buffers()} - own
    model.load_state_dict({k: v for k, v in scripted.state_dict().items()
                           if k not in transient})
    export(model, cfg, path, meta["training"])
    return meta["training"]


def read_meta(path: str | os.PathLike) -> dict:
    """The metadata of an exported model, read with ``torch.jit.load`` alone."""
    extra = {"meta.json": ""}
    torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    return json.loads(extra["meta.json"])


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m training.export",
        description="Export a training checkpoint (python -m training.train --out DIR writes "
                    "DIR/ckpt.pt) as a TorchScript model with its metadata inside, or "
                    "(--model) an exported model's weights again with today's code.")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="path to ckpt.pt")
    src.add_argument("--model", help="an exported model (.pt) to export again")
    ap.add_argument("--out", required=True, help="the .pt file to write")
    args = ap.parse_args(argv)
    if args.checkpoint:
        summary = export_checkpoint(args.checkpoint, args.out)
    else:
        summary = reexport(args.model, args.out)
    print(json.dumps({"out": args.out, "iters": summary["iters"],
                      "final_val": summary["final_val"]}))


if __name__ == "__main__":
    main()
