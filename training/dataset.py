"""Write an experiment set (SPEC 4) of instances drawn from a plant class (SPEC 1, 11).

    python -m training.dataset --n 100 --T 500 --seed 1 --out test.npz
    python -m training.dataset --n 50 --T 1000 --seed 3 --inputs operating --out op.npz
    python -m training.dataset --plant quadruple_tank --n 100 --seed 1 --out runs/qt.npz

``--plant`` names a built-in class or a plant-class file (default the evaporator); ``--T``
defaults to the class's ``T``.

``--inputs`` picks the kind of input (SPEC 1.4, :data:`training.simulate.INPUT_KINDS`): the
paper's PRBS by default, or a slower and smaller PRBS, random level steps, a plant at rest
at u_s that is then moved, smooth sinusoids (not in the training prior), or the training
mixture; the kind's own options are ``--amplitude`` (in the units of the inputs; the class's
``u_amplitude``, the whole band, by default), ``--hold-min`` and ``--hold-max``.

The instances are drawn by :func:`training.simulate.sample_instances` with one generator
``torch.Generator(device).manual_seed(seed)``, in consecutive chunks of ``--chunk``
instances (each chunk one call, all calls sharing that generator). The set is therefore a
function of ``(n, T, seed, chunk)`` (and the device's random stream); with ``n <= chunk``
it is exactly ``sample_instances(n, T, torch.Generator().manual_seed(seed))``.
Prints a one-line JSON summary.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import torch
from tqdm import tqdm

from plants import registry
from plants.declaration import PlantClassError
from training.io import save_experiments
from training.simulate import DEFAULT_PRIOR, INPUT_KINDS, ClassPrior, class_prior, sample_instances

DEFAULT_CHUNK = 1000  # instances per simulator call: large batches are cheap per instance


def make_set(n: int, T: int, seed: int, chunk: int = DEFAULT_CHUNK, device: str = "cpu",
             progress: bool = True, prior: ClassPrior = DEFAULT_PRIOR) -> tuple[dict, int]:
    """Draw ``n`` instances of length ``T``; return (float64 CPU tensors, n_rejected)."""
    if n < 1 or T < 1 or chunk < 1:
        raise ValueError(f"n, T and chunk must be >= 1, got n={n}, T={T}, chunk={chunk}")
    gen = torch.Generator(device=device).manual_seed(seed)
    parts: dict[str, list[torch.Tensor]] = {}
    n_rejected = 0
    with tqdm(total=n, unit="inst", desc="instances", disable=not progress or n <= chunk,
              file=sys.stderr) as bar:
        for start in range(0, n, chunk):
            m = min(chunk, n - start)
            got = sample_instances(m, T, gen, prior, device=device)
            n_rejected += got.pop("n_rejected")
            for key, val in got.items():
                parts.setdefault(key, []).append(val.cpu())
            bar.update(m)
    return {key: torch.cat(vals) for key, vals in parts.items()}, n_rejected


def input_prior(kind: str, amplitude: float | None = None, hold_min: int | None = None,
                hold_max: int | None = None, plant: str = registry.DEFAULT) -> ClassPrior:
    """The prior of the class ``plant`` with inputs of ``kind`` and the kind's options (None:
    its default). ``amplitude`` is in the inputs' units, the same for every channel."""
    p = class_prior(plant, inputs=kind)
    if amplitude is not None and not amplitude > 0:
        raise ValueError(f"--amplitude must be > 0, got {amplitude}")
    if amplitude is not None:  # the prior's amplitudes are fractions of the class's band
        band = set(p.cls.u_amplitude)
        if len(band) != 1:
            raise ValueError("--amplitude needs a class whose inputs share one u_amplitude; "
                             f"{p.cls.name!r} has {p.cls.u_amplitude}")
        amplitude = amplitude / band.pop()
    changes: dict = {}
    if kind == "prbs":
        changes = {"prbs_amplitude": amplitude, "hold_min": hold_min, "hold_max": hold_max}
    elif kind == "slow_prbs":
        lo, hi = hold_min or p.slow_hold[0], hold_max or p.slow_hold[1]
        changes = {"slow_hold": (lo, hi),
                   "slow_amplitude": (amplitude, amplitude) if amplitude else None}
    elif kind in ("steps", "operating", "sines"):
        changes = {"band": amplitude, "step_hold_max": hold_max}
    p = dataclasses.replace(p, **{k: v for k, v in changes.items() if v is not None})
    for lo, hi in ((p.hold_min, p.hold_max), p.slow_hold, (1, p.step_hold_max)):
        if not 1 <= lo <= hi:
            raise ValueError(f"hold lengths need 1 <= hold-min <= hold-max, got {lo}..{hi}")
    return p


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m training.dataset",
        description="Draw N instances of a plant class (random parameters, initial state, "
                    "input and noise; instances leaving the physical range are redrawn) and "
                    "write them as an experiment set (.npz, SPEC 4: u, y, x, x_noiseless, "
                    "params, param_names, Ts, plant, plant_fingerprint).")
    parser.add_argument("--plant", default=registry.DEFAULT,
                        help="the class: a built-in name (" + ", ".join(registry.BUILTIN)
                             + ") or a plant-class file (default: evaporator)")
    parser.add_argument("--n", type=int, required=True, help="number of instances (N)")
    parser.add_argument("--T", type=int, default=None,
                        help="samples per instance, k = 0..T-1 (default: the class's T; the "
                             "evaporator 500, Ts = 1 s)")
    parser.add_argument("--seed", type=int, required=True,
                        help="seed of the torch.Generator that draws everything; use a seed "
                             "distinct from training for test sets")
    parser.add_argument("--out", required=True, help="output file (.npz), overwritten")
    parser.add_argument("--device", default="cpu",
                        help="torch device that simulates (default cpu; e.g. cuda). The "
                             "random stream, hence the set, differs between devices")
    parser.add_argument("--chunk", type=int, default=DEFAULT_CHUNK,
                        help=f"instances per simulator call (default {DEFAULT_CHUNK}); part of "
                             "what determines the set, keep it fixed to reproduce one")
    parser.add_argument("--inputs", choices=INPUT_KINDS, default="prbs",
                        help="input kind, levels relative to the class's band u_s +/- "
                             "u_amplitude (the evaporator's +/-20 in these examples). prbs "
                             "(default, the paper's): +/-20 around u_s, holds "
                             "2..10; slow_prbs: +/-10, holds 10..100; steps: levels uniform "
                             "in u_s +/-20, holds log-uniform 1..500; operating: at rest at "
                             "u_s for 10..50%% of T, then steps; sines: one sinusoid per "
                             "channel, periods 30..400 s (not in the training prior); "
                             "mixture: the training prior")
    parser.add_argument("--amplitude", type=float, default=None,
                        help="prbs and slow_prbs: the level +/-A around u_s; steps, "
                             "operating, sines: the band u_s +/-A (default the class's "
                             "u_amplitude, slow_prbs half of it)")
    parser.add_argument("--hold-min", type=int, default=None,
                        help="prbs and slow_prbs: shortest hold [samples]")
    parser.add_argument("--hold-max", type=int, default=None,
                        help="prbs and slow_prbs: longest hold; steps, operating: the "
                             "longest of the log-uniform holds")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        prior = input_prior(args.inputs, args.amplitude, args.hold_min, args.hold_max,
                            args.plant)
    except (ValueError, PlantClassError) as e:
        parser.error(str(e))
    pc = prior.cls
    T = pc.T if args.T is None else args.T

    t0 = time.perf_counter()
    try:
        sets, n_rejected = make_set(args.n, T, args.seed, args.chunk, args.device,
                                    progress=not args.quiet, prior=prior)
    except ValueError as e:
        parser.error(str(e))
    save_experiments(args.out, {**sets, "Ts": pc.Ts}, pc)
    summary = {
        "out": args.out, "plant": pc.name, "fingerprint": pc.fingerprint, "n": args.n,
        "T": T, "seed": args.seed, "chunk": args.chunk, "inputs": args.inputs,
        "device": args.device, "n_rejected": n_rejected,
        # rejected among the candidates drawn (the accepted surplus of a last round not counted)
        "rejected_fraction": round(n_rejected / (args.n + n_rejected), 4),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
