"""Run estimator backends on an experiment set and score them (SPEC 5), for any plant class.

    python -m training.evaluate --test-set test.npz --out results/ \
        [--model models/meta_filter.pt] [--backends meta_filter,ekf_oracle,...]
    python -m training.evaluate --test-set runs/qt.npz --out runs/qt_eval \
        --backends ekf_oracle,ekf_augmented,ekf_augmented_all,ekf_nominal

The set's class is the one it names (``plant``); a set without one is read as ``--plant``
(default the evaporator). The EKFs follow the class; ``ekf_augmented_all`` augments every
parameter that has a spread (from nominal, with its prior's variance), a reference beside
the class's own ``ekf_augmented``. The particle filters are the evaporator's only.

Every backend is a :class:`filters.base.StreamingFilter`, the very object the
service keeps per session, fed one sample at a time exactly as the service feeds it: for
each instance ``reset()``, then ``est = f.step(u[k], y[k])`` for k = 0..T-1. Only the
``step`` call is timed (CPU time of this process by default, ``time.process_time_ns``), so
``ms_per_step`` is the cost of the estimator call alone.

Writes ``metrics.json``, ``estimates.npz`` (NAME -> x_hat (N,T,nx), NAME_std -> (N,T,nx)),
``timings.npz`` (NAME -> ms per step (N,T)), ``report.md`` and PNG figures
(:mod:`training.report`). :func:`evaluate` does the same from Python.

A step that raises ``FloatingPointError`` (the estimate diverged) ends that instance for
that backend: its remaining estimates are NaN, the instance is left out of the backend's
metrics and counted in ``n_failed``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from filters.base import StreamingFilter
from plants import registry
from plants.declaration import PlantClass
from training.io import load_experiments

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODEL = REPO / "models" / "meta_filter.pt"
DEFAULT_BACKENDS = ("meta_filter", "ekf_oracle", "ekf_augmented", "ekf_nominal")
CLASS_BACKENDS = ("ekf_augmented_all",)  # the default's, for classes other than the evaporator


def default_model(pc: PlantClass) -> Path:
    """The shipped model of a class: the evaporator's ``models/meta_filter.pt``, another
    class's ``models/<name>.pt`` (where the service looks for it too)."""
    return DEFAULT_MODEL if pc.name == "evaporator" else REPO / "models" / f"{pc.name}.pt"
COVERAGE_Z = 1.96  # two-sided 95% interval of a Gaussian
SPLIT_K = (50, 500)  # RMSE before/after these samples (the paper's ~50 s transient; n_ctx)
LATE_K = 200  # RMSE before/after: how much the filter keeps identifying the plant late


@dataclass(frozen=True)
class Options:
    """What the backend factories need besides an instance's parameters."""

    model_path: Path = DEFAULT_MODEL
    pf_particles: int = 20000
    seed: int = 0  # seeds class_pf
    Ts: float | None = None  # the set's sampling time [s]; only the EKFs accept another one
    plant: PlantClass = registry.builtin("evaporator")


def _needs_nominal_Ts(name: str, opt: Options) -> None:
    if opt.Ts is not None and opt.Ts != opt.plant.Ts:
        raise ValueError(f"{name} is defined for Ts = {opt.plant.Ts} s; the set has "
                         f"Ts = {opt.Ts} s")


def _evaporator_only(name: str, opt: Options) -> None:
    if opt.plant.name != "evaporator":
        raise ValueError(f"{name} is written for the evaporator only, not {opt.plant.name!r}")


@functools.lru_cache(maxsize=2)
def _meta_engine(model_path: str):
    """Load the meta-filter engine once per path (imported lazily: the EKF-only path
    must work without it)."""
    from filters.meta import load_meta_filter

    return load_meta_filter(model_path)


def _meta_filter(params: np.ndarray, opt: Options) -> StreamingFilter:
    _needs_nominal_Ts("meta_filter", opt)
    from filters.meta import MetaFilter

    return MetaFilter(_meta_engine(str(opt.model_path)))


def _meta_filter_full_window(params: np.ndarray, opt: Options) -> StreamingFilter:
    """The paper's deployment: the whole sliding window recomputed at every sample (slow)."""
    _needs_nominal_Ts("meta_filter_full_window", opt)
    from filters.meta import FullWindowMetaFilter

    return FullWindowMetaFilter(_meta_engine(str(opt.model_path)))


def _ekf_oracle(params: np.ndarray, opt: Options) -> StreamingFilter:
    from filters.ekf import EKF

    return EKF(params, Ts=opt.Ts, plant=opt.plant)


def _ekf_augmented(params: np.ndarray, opt: Options) -> StreamingFilter:
    from filters.ekf import AugmentedEKF

    # the class's augment estimated (from nominal), the other parameters given
    return AugmentedEKF(params, Ts=opt.Ts, plant=opt.plant)


def _ekf_augmented_all(params: np.ndarray, opt: Options) -> StreamingFilter:
    from filters.ekf import AugmentedEKF, every_parameter_augment

    # every parameter with a spread estimated, from nominal: knows the class, not the plant
    return AugmentedEKF(None, Ts=opt.Ts, plant=opt.plant,
                        augment=every_parameter_augment(opt.plant))


def _ekf_nominal(params: np.ndarray, opt: Options) -> StreamingFilter:
    from filters.ekf import EKF

    # nominal parameters: what a user without a model has
    return EKF(None, Ts=opt.Ts, plant=opt.plant)


def _class_pf(params: np.ndarray, opt: Options) -> StreamingFilter:
    _evaporator_only("class_pf", opt)
    _needs_nominal_Ts("class_pf", opt)
    from training.class_pf import ClassParticleFilter

    return ClassParticleFilter(n_particles=opt.pf_particles, seed=opt.seed)


def _class_ekf_pf(params: np.ndarray, opt: Options) -> StreamingFilter:
    _evaporator_only("class_ekf_pf", opt)
    _needs_nominal_Ts("class_ekf_pf", opt)
    from training.class_pf import ClassEKFParticleFilter

    return ClassEKFParticleFilter(n_particles=opt.pf_particles, seed=opt.seed)


# name -> factory(params (19,), options) -> a fresh StreamingFilter for one instance.
BACKENDS: dict[str, Callable[[np.ndarray, Options], StreamingFilter]] = {
    "meta_filter": _meta_filter,
    "meta_filter_full_window": _meta_filter_full_window,
    "ekf_oracle": _ekf_oracle,
    "ekf_augmented": _ekf_augmented,
    "ekf_augmented_all": _ekf_augmented_all,
    "ekf_nominal": _ekf_nominal,
    "class_pf": _class_pf,
    "class_ekf_pf": _class_ekf_pf,
}
CLOCKS = {"process": time.process_time_ns, "perf": time.perf_counter_ns}


@dataclass
class Run:
    """One backend over the set: x_hat, x_std (n,T,nx) (x_std None if not given), ms (n,T)."""

    x_hat: np.ndarray
    x_std: np.ndarray | None
    ms: np.ndarray
    failed: list[int]


def _close(f: StreamingFilter) -> None:
    """Release what a filter holds outside itself (a meta-filter stream's cache slot)."""
    close = getattr(f, "close", None)
    if callable(close):
        close()


def run_backend(name: str, make: Callable[[np.ndarray], StreamingFilter], data: dict,
                clock: Callable[[], int] = time.process_time_ns, progress: bool = True) -> Run:
    """Stream every instance of ``data`` (validated experiment set) through ``make(params)``."""
    N, T = data["u"].shape[:2]
    nx = data["x"].shape[-1]
    x_hat = np.full((N, T, nx), np.nan)
    x_std = np.full((N, T, nx), np.nan)
    ns = np.zeros((N, T), dtype=np.int64)
    failed: list[int] = []
    has_std = True
    for i in tqdm(range(N), desc=name, unit="inst", disable=not progress, file=sys.stderr):
        f = make(data["params"][i])
        try:
            f.reset()
            u, y = data["u"][i], data["y"][i]
            for k in range(T):
                uk, yk = u[k], y[k]
                try:
                    t0 = clock()
                    est = f.step(uk, yk)
                    t1 = clock()
                except FloatingPointError:
                    failed.append(i)
                    break
                ns[i, k] = t1 - t0
                if est.k != k:
                    raise RuntimeError(f"{name}: instance {i} step {k} gave k={est.k}")
                x_hat[i, k] = est.x_hat
                if has_std and est.x_std is not None:
                    x_std[i, k] = est.x_std
                else:
                    has_std = False
        finally:
            _close(f)
    ok = np.setdiff1d(np.arange(N), failed)
    has_std = has_std and bool(np.isfinite(x_std[ok]).all())
    return Run(x_hat, x_std if has_std else None, ns / 1e6, failed)


def _per_state(v: np.ndarray) -> list[float | None]:
    return [None if not np.isfinite(a) else float(a) for a in v]


def _rmse(err: np.ndarray) -> list[float | None]:
    """err (n, t, nx) -> per-state RMSE over instances and samples."""
    return _per_state(np.sqrt(np.mean(err**2, axis=(0, 1))))


def unphysical(pc: PlantClass, x_hat: np.ndarray) -> int:
    """How many estimates (samples x states) lie outside their state's physical range (SPEC
    1.6: the evaporator's 0 < X2 <= 100, P2 > 0; NaN counts)."""
    inside = np.isfinite(x_hat)
    for i, v in enumerate(pc.states):
        with np.errstate(invalid="ignore"):
            if v.low is not None:
                inside[..., i] &= x_hat[..., i] > v.low
            if v.high is not None:
                inside[..., i] &= x_hat[..., i] <= v.high
    return int((~inside.all(axis=-1)).sum())


def backend_metrics(data: dict, run: Run, pc: PlantClass | None = None) -> dict:
    """The SPEC 5 metrics of one backend (instances that failed are left out)."""
    pc = pc or registry.load(str(data.get("plant", registry.DEFAULT)))
    T = data["u"].shape[1]
    ok = np.setdiff1d(np.arange(data["u"].shape[0]), run.failed)
    x_hat = run.x_hat[ok]
    err = {t: data[t][ok] - x_hat for t in ("x", "x_noiseless")}
    m: dict = {
        "rmse": {t: _rmse(e) for t, e in err.items()},
        "mae": {t: _per_state(np.mean(np.abs(e), axis=(0, 1))) for t, e in err.items()},
        f"rmse_first{SPLIT_K[0]}": {t: _rmse(e[:, :SPLIT_K[0]]) for t, e in err.items()},
        f"rmse_after{SPLIT_K[0]}": {t: _rmse(e[:, SPLIT_K[0]:]) for t, e in err.items()},
        # samples whose estimate no plant can have (SPEC 1.6; NaN counts)
        "n_unphysical": unphysical(pc, x_hat),
    }
    if LATE_K < T:
        m[f"rmse_first{LATE_K}"] = {t: _rmse(e[:, :LATE_K]) for t, e in err.items()}
        m[f"rmse_after{LATE_K}"] = {t: _rmse(e[:, LATE_K:]) for t, e in err.items()}
    if SPLIT_K[1] < T:
        # Streams longer than n_ctx: the samples before it (past the transient) against after.
        a, b = SPLIT_K
        m[f"rmse_{a}to{b}"] = {t: _rmse(e[:, a:b]) for t, e in err.items()}
        m[f"rmse_after{b}"] = {t: _rmse(e[:, b:]) for t, e in err.items()}
    if run.x_std is not None:
        inside = np.abs(err["x"]) <= COVERAGE_Z * run.x_std[ok]
        m["coverage95"] = {"x": _per_state(inside.mean(axis=(0, 1)))}
    ms = run.ms[ok].ravel()
    m["ms_per_step"] = {
        "mean": float(ms.mean()) if ms.size else None,
        "std": float(ms.std()) if ms.size else None,
        "p50": float(np.percentile(ms, 50)) if ms.size else None,
        "p99": float(np.percentile(ms, 99)) if ms.size else None,
    }
    m["n_failed"] = len(run.failed)
    if run.failed:
        m["failed_instances"] = run.failed
    return m


def machine_info() -> dict:
    """Where the numbers were measured."""
    return {
        "platform": platform.platform(), "processor": platform.processor() or None,
        "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(), "numpy": np.__version__,
        "torch": torch.__version__,
    }


def _parse_instances(text: str | None, N: int) -> tuple[int, int]:
    """'I0:I1' (either side may be empty) -> (i0, i1) with 0 <= i0 < i1 <= N."""
    if text is None:
        return 0, N
    try:
        a, b = text.split(":")
        i0, i1 = int(a) if a.strip() else 0, int(b) if b.strip() else N
    except ValueError:
        raise ValueError(f"--instances must look like I0:I1 (e.g. 0:10), got {text!r}") from None
    if not 0 <= i0 < i1 <= N:
        raise ValueError(f"--instances {text!r}: need 0 <= I0 < I1 <= N = {N}")
    return i0, i1


def evaluate(test_set_path: str | os.PathLike, out_dir: str | os.PathLike,
             backends: list[str] | tuple[str, ...] | None = None,
             model_path: str | os.PathLike | None = None, instances: str | None = None,
             threads: int = 1, pf_particles: int = 20000, seed: int = 0,
             clock: str = "process", figures: bool = True, progress: bool = True,
             command: str | None = None, plant: str | PlantClass | None = None) -> dict:
    """Run ``backends`` on the set, write the outputs into ``out_dir``, return metrics.

    ``backends``: default :data:`DEFAULT_BACKENDS`, and for a class other than the
    evaporator also :data:`CLASS_BACKENDS`. ``plant``: the class of a set that names none
    (a set that names one must name this one). ``model_path``: default the class's shipped
    model (:func:`default_model`); a model whose ``meta.json`` names another class, or
    another fingerprint of it, is refused.

    ``instances``: ``"I0:I1"`` for a subset. ``threads``: torch intra-op threads.
    ``clock``: ``"process"`` (CPU time) or ``"perf"`` (wall time) around each step.
    Raises ``ValueError`` for an unknown backend, a bad subset, a set that breaks SPEC 4,
    a ``Ts`` other than 1 s for meta_filter or class_pf (the EKFs take any ``Ts``), and
    ``FileNotFoundError`` for a missing model.
    """
    full = load_experiments(test_set_path, plant)
    pc = registry.load(plant if plant is not None else str(full["plant"]))
    if backends is None:
        backends = DEFAULT_BACKENDS + (CLASS_BACKENDS if pc.name != "evaporator" else ())
    unknown = [b for b in backends if b not in BACKENDS]
    if unknown or not backends:
        raise ValueError(f"unknown backend(s) {unknown}; known: {', '.join(BACKENDS)}")
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {list(CLOCKS)}, got {clock!r}")
    model_path = Path(model_path) if model_path else default_model(pc)
    uses_model = [b for b in backends if b.startswith("meta_filter")]
    if uses_model and not model_path.is_file():
        raise FileNotFoundError(
            f"meta_filter model not found: {model_path}; pass --model, or run only the "
            f"EKFs with --backends ekf_oracle,ekf_augmented,ekf_nominal")
    if uses_model:
        check_model_class(model_path, pc)
    opt = Options(model_path, pf_particles, seed, float(full["Ts"]), pc)
    i0, i1 = _parse_instances(instances, full["u"].shape[0])
    data = {k: (v[i0:i1] if k in ("u", "y", "x", "x_noiseless", "params") else v)
            for k, v in full.items()}
    torch.set_num_threads(threads)
    makers = {b: functools.partial(BACKENDS[b], opt=opt) for b in backends}
    for b, make in makers.items():  # fail fast (missing module, bad model) before any run
        try:
            _close(make(data["params"][0]))
        except ImportError as e:
            raise ValueError(f"backend {b} is not available here: {e}") from e

    runs = {b: run_backend(b, make, data, CLOCKS[clock], progress) for b, make in makers.items()}

    N, T = data["u"].shape[:2]
    metrics = {
        "test_set": os.fspath(test_set_path), "plant": pc.name,
        "plant_fingerprint": pc.fingerprint, "state_names": list(pc.state_names),
        "n": N, "T": T, "Ts": float(data["Ts"]),
        "instances": [i0, i1],
        "model": os.fspath(opt.model_path) if uses_model else None,
        "clock": {"process": "time.process_time_ns (CPU)",
                  "perf": "time.perf_counter_ns (wall)"}[clock],
        "command": command, "machine": machine_info(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "backends": {b: backend_metrics(data, r, pc) for b, r in runs.items()},
    }
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    est = {b: r.x_hat for b, r in runs.items()}
    est.update({f"{b}_std": r.x_std for b, r in runs.items() if r.x_std is not None})
    np.savez(out / "estimates.npz", **est)
    np.savez(out / "timings.npz", **{b: r.ms for b, r in runs.items()})
    from training import report  # matplotlib only when writing the report

    report.write(out, metrics, data, runs, with_figures=figures)
    return metrics


def check_model_class(model_path: Path, pc: PlantClass) -> None:
    """``ValueError`` unless the model at ``model_path`` serves ``pc`` as declared today
    (:func:`filters.meta.check_model_class`)."""
    from filters.meta import check_model_class as check
    from training.export import read_meta

    try:
        check(read_meta(model_path), pc)
    except ValueError as e:
        raise ValueError(f"{model_path} is {e}") from None


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m training.evaluate",
        description="Stream every instance of an experiment set (SPEC 4 .npz) through each "
                    "estimator backend, one sample at a time as the service does, and write "
                    "metrics.json, estimates.npz, timings.npz, report.md and PNG figures "
                    "into --out. RMSE and MAE are over all instances and samples, against "
                    "the true state x and the noiseless state x_noiseless.")
    parser.add_argument("--test-set", required=True, help="experiment set (.npz, SPEC 4)")
    parser.add_argument("--out", required=True, help="output folder (created; files overwritten)")
    parser.add_argument("--model", default=None,
                        help="meta-filter TorchScript model (default: the shipped model of "
                             f"the set's class, the evaporator's {DEFAULT_MODEL}); only read "
                             "when meta_filter runs")
    parser.add_argument("--plant", default=None,
                        help="the class of a set that names none (a built-in name or a "
                             "plant-class file; default evaporator); a set that names its "
                             "class must name this one")
    parser.add_argument("--backends", default=None,
                        help="comma-separated subset of " + ", ".join(BACKENDS) + " (default "
                             + ",".join(DEFAULT_BACKENDS) + ", and for other classes "
                             + ",".join(CLASS_BACKENDS) + "). ekf_oracle: EKF with each "
                             "instance's parameters; ekf_augmented: EKF estimating the "
                             "class's augment (the evaporator: UA2), other parameters given; "
                             "ekf_augmented_all: EKF estimating every parameter with a "
                             "spread, from nominal; ekf_nominal: EKF with nominal parameters; "
                             "class_pf: particle filter over the class prior (slow); "
                             "class_ekf_pf: particles over the parameters, each with an EKF "
                             "of the state (Rao-Blackwellised, about 12 ms a step at 20000)")
    parser.add_argument("--instances", default=None, metavar="I0:I1",
                        help="evaluate only instances I0..I1-1 (Python slice; default all)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads during the runs (default 1)")
    parser.add_argument("--pf-particles", type=int, default=20000,
                        help="particles of class_pf and class_ekf_pf (default 20000)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of class_pf and class_ekf_pf (default 0)")
    parser.add_argument("--clock", choices=list(CLOCKS), default="process",
                        help="what times each step: process = CPU time of this process "
                             "(default), perf = wall-clock time")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    backends = (None if args.backends is None
                else [b.strip() for b in args.backends.split(",") if b.strip()])
    command = "python -m training.evaluate " + shlex.join(
        sys.argv[1:] if argv is None else argv)
    try:
        metrics = evaluate(args.test_set, args.out, backends, args.model, args.instances,
                           args.threads, args.pf_particles, args.seed, args.clock,
                           figures=not args.no_figures, progress=not args.quiet,
                           command=command, plant=args.plant)
    except (ValueError, FileNotFoundError) as e:
        parser.error(str(e))
    summary = {b: {"rmse_x": m["rmse"]["x"], "ms_per_step": m["ms_per_step"]["mean"]}
               for b, m in metrics["backends"].items()}
    print(json.dumps({"out": args.out, "n": metrics["n"], "T": metrics["T"],
                      "backends": summary}))
    return metrics


if __name__ == "__main__":
    main()
