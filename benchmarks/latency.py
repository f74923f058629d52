"""Per-step latency of every backend on one experiment, side by side in one run (SPEC 5).

    python -m benchmarks.latency --model models/meta_filter.pt --steps 2000 --json bench.json

Backends: the paper's deployment (``meta_filter_full_window``: the whole sliding window
recomputed at every sample), the service's streaming path (``meta_filter``: KV cache,
rebuilt whenever it fills, see ``filters.meta``), and the EKFs (oracle, augmented,
nominal). Each step call is timed alone with ``perf_counter_ns``; torch runs on one thread.

Then the batched streaming step (``batched_step``): B = 1, 16, 64 and 256 long streams
(restored past n_ctx at different points of their window cycle, so their windows differ in
length and rebuilds fall on different ticks) advanced together by ``step_many``; the cost per
session-step is the total time over B x ticks, rebuilds included (one window re-encoded per
stream every ``n_ctx - anchor - keep + 1`` samples), and, apart, the same for streams whose
windows (of different lengths too) have room for every tick (``..._no_rebuild``). Beside it,
the attention floor (``attention_floor_us``): ``scaled_dot_product_attention`` alone for one
query per stream over a cache laid out as the engine's, the streams' mean window read, every
layer, in the engine's cache dtype; ``attention_floor_shared_kv_us`` the same with one key and
value head shared by the query heads (what a model retrained that way would read). The
machine's one-core memory read rate is ``machine.memory_read_gb_s``.
``kv_cache_bf16``: the same model with its KV cache in bfloat16 (``EVAP_KV_CACHE``): how far
its estimates are from the float32 cache's (which equal ``forward``) over the experiment,
the batched step of both caches taking turns tick by tick (a ratio under the same
conditions), and the bfloat16 cache's own ``batched_step`` figures. ``rebuild``: the
one-stream call that rebuilds a full window (the latency spike of each window cycle; files
with ``extend`` re-encode only the latest samples after the cached prefix).
``--compare-model`` runs the batched step of another model file (e.g. one exported before
``extend`` or before the strided cache layout) taking turns with the model's, tick by tick,
and the rebuild of both: ratios under the same conditions.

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
import torch.nn.functional as F

from filters.ekf import EKF, AugmentedEKF
from filters.meta import DEFAULT_MODEL, FullWindowMetaFilter, MetaFilter, load_meta_filter
from plants import evaporator as plant

BATCH_SIZES = (1, 16, 64, 256)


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


def _ticks(B: int) -> int:
    return max(50, 1000 // B)


def _stream_lengths(engine, B: int, room: int = 0) -> np.ndarray:
    """B stream lengths past n_ctx at different phases of the window cycle: the whole cycle
    (rebuilds fall on different ticks), or, with ``room`` > 0, only phases whose windows
    (of different lengths) stay short of full for ``room`` more samples."""
    period = engine.n_ctx - engine.anchor - engine.keep + 1  # samples between two rebuilds
    phases = max(1, period - room - 1) if room else period
    return engine.n_ctx + 1 + (np.arange(B) * 53) % phases


def batched_cost(engine, u: np.ndarray, y: np.ndarray, sizes=BATCH_SIZES) -> dict:
    """Cost of ``step_many`` per session-step for each batch size B (see the docstring)."""
    tokens = np.concatenate([u, y], axis=1)
    out = {}
    for B in sizes:
        ticks = _ticks(B)
        mixed = _stream_lengths(engine, B)
        room = _stream_lengths(engine, B, room=ticks)
        calls, mean_window = _timed_ticks(engine, tokens, mixed, ticks)
        steady, _ = _timed_ticks(engine, tokens, room, ticks)
        out[str(B)] = {"us_per_session_step": float(calls.sum() / (B * ticks)),
                       "us_per_session_step_no_rebuild": float(steady.sum() / (B * ticks)),
                       "call_us_p50": float(np.percentile(calls, 50)),
                       "call_us_p99": float(np.percentile(calls, 99)), "ticks": ticks,
                       "mean_window": mean_window,
                       "attention_floor_us": attention_floor(engine, B, round(mean_window)),
                       "attention_floor_shared_kv_us": attention_floor(
                           engine, B, round(mean_window), kv_heads=1)}
    return out


def _restored(engine, tokens: np.ndarray, lengths: np.ndarray, ticks: int):
    """One stream per length, each restored from its own offset of ``tokens``, and where
    each one's next samples start in ``tokens``."""
    offsets = np.arange(len(lengths)) % 97
    if int((offsets + lengths).max()) + ticks > len(tokens):
        raise SystemExit(f"the batched bench needs {int((offsets + lengths).max()) + ticks} "
                         "samples: raise --steps")
    streams = [engine.open() for _ in lengths]
    for i, s in enumerate(streams):
        engine.restore([s], tokens[None, offsets[i]:offsets[i] + lengths[i]])
    return streams, offsets + lengths


def _timed_ticks(engine, tokens: np.ndarray, lengths: np.ndarray, ticks: int):
    """Restore one stream per length, then time ``ticks`` calls of ``step_many`` on all of
    them: the calls' us, the mean window."""
    streams, start = _restored(engine, tokens, lengths, ticks)
    mean_window = float(np.mean([s.pos for s in streams]))
    calls = np.empty(ticks)
    for t in range(ticks):
        w = tokens[start + t]
        t0 = time.perf_counter_ns()
        engine.step_many(streams, w[:, :2], w[:, 2:])
        calls[t] = (time.perf_counter_ns() - t0) * 1e-3
    for s in streams:
        engine.close(s)
    return calls, mean_window


def batched_ab(engines: dict, u: np.ndarray, y: np.ndarray, sizes=BATCH_SIZES) -> dict:
    """The batched step of each engine (a float32 and a bfloat16 cache of one model, or two
    model files) on the same streams (the mixed phases of ``batched_cost``, rebuilds
    included), the engines taking turns tick by tick: a ratio measured under the same
    conditions."""
    tokens = np.concatenate([u, y], axis=1)
    first = next(iter(engines.values()))
    out = {}
    for B in sizes:
        ticks = _ticks(B)
        lengths = _stream_lengths(first, B)
        runs = {name: _restored(e, tokens, lengths, ticks) for name, e in engines.items()}
        spent = dict.fromkeys(engines, 0)
        for t in range(ticks):
            for name, e in engines.items():
                streams, start = runs[name]
                w = tokens[start + t]
                t0 = time.perf_counter_ns()
                e.step_many(streams, w[:, :2], w[:, 2:])
                spent[name] += time.perf_counter_ns() - t0
        for name, e in engines.items():
            for s in runs[name][0]:
                e.close(s)
        out[str(B)] = {f"{name}_us_per_session_step": spent[name] * 1e-3 / (B * ticks)
                       for name in engines}
    return out


def kv_cache_agreement(exact, other, u: np.ndarray, y: np.ndarray) -> dict:
    """Largest and mean |difference| of ``other``'s estimates from ``exact``'s (which equal
    ``forward`` on the window), one stream of the whole experiment, rebuilds included."""
    a, b = MetaFilter(exact), MetaFilter(other)
    d_mean, d_std = [], []
    for k in range(len(u)):
        ea, eb = a.step(u[k], y[k]), b.step(u[k], y[k])
        d_mean.append(np.abs(ea.x_hat - eb.x_hat))
        d_std.append(np.abs(ea.x_std - eb.x_std))
    a.close()
    b.close()
    d_mean, d_std = np.array(d_mean), np.array(d_std)
    return {"x_hat_max_abs": d_mean.max(0).tolist(), "x_hat_mean_abs": d_mean.mean(0).tolist(),
            "x_std_max_abs": d_std.max(0).tolist(), "samples": len(u)}


def rebuild_cost(engine, u: np.ndarray, y: np.ndarray, reps: int = 30) -> dict:
    """The one-stream call that rebuilds a full window (a stream restored to exactly n_ctx
    samples, then stepped once), ms: the latency spike every stream meets once per window
    cycle."""
    tokens = np.concatenate([u, y], axis=1)
    n = engine.n_ctx
    if len(tokens) < n + reps:
        raise SystemExit(f"the rebuild bench needs {n + reps} samples: raise --steps")
    ms = np.empty(reps)
    for r in range(reps):
        s = engine.open()
        engine.restore([s], tokens[None, r:r + n])
        t0 = time.perf_counter_ns()
        engine.step_many([s], u[r + n][None], y[r + n][None])
        ms[r] = (time.perf_counter_ns() - t0) * 1e-6
        assert s.pos < n, "the timed call did not rebuild the window"
        engine.close(s)
    return {"p50_ms": float(np.percentile(ms, 50)), "min_ms": float(ms.min()), "reps": reps,
            "from_prefix": engine.rebuild_from_prefix}


def batched_report(engine, model: str, exp: dict) -> dict:
    layout = "strided" if engine.strided_cache else "gathered (exported before the strided one)"
    return {"model": model, "cache_layout": layout,
            "sizes": batched_cost(engine, exp["u"], exp["y"]),
            "rebuild": rebuild_cost(engine, exp["u"], exp["y"])}


def attention_floor(engine, B: int, n_keys: int, reps: int = 20, kv_heads: int | None = None
                    ) -> float:
    """us per session-step of SDPA alone, one query per stream, every layer, over a cache
    laid out as the engine's (``n_ctx`` positions a slot, the first ``n_keys`` read: a
    strided view) in the engine's cache dtype (float32, or bfloat16 for ``kv_bf16``). Every
    layer has its own keys and values, as in the engine: at B = 256 they are 100-260 MB,
    read from memory at every step (one layer's alone would stay in the last-level cache
    and read faster than the engine ever can).

    ``kv_heads``: that many key/value heads shared by the query heads (a model that shares
    them, not the shipped one): what fewer bytes per position would give; the queries of
    one key/value head are then rows of one attention."""
    cfg = engine.meta["config"]
    H, dh = cfg["n_head"], cfg["d_model"] // cfg["n_head"]
    hkv = kv_heads or H
    dtype = torch.bfloat16 if engine.kv_bf16 else torch.float32
    g = torch.Generator().manual_seed(0)
    q = torch.randn(B, hkv, H // hkv, dh, generator=g).to(dtype)
    cache = torch.randn(cfg["n_layer"], 2, B, hkv, engine.n_ctx, dh, generator=g).to(dtype)
    kv = cache[:, :, :, :, :n_keys]
    with torch.inference_mode():
        for layer in range(cfg["n_layer"]):  # warm-up
            F.scaled_dot_product_attention(q, kv[layer, 0], kv[layer, 1])
        t0 = time.perf_counter_ns()
        for _ in range(reps):
            for layer in range(cfg["n_layer"]):
                F.scaled_dot_product_attention(q, kv[layer, 0], kv[layer, 1])
    return (time.perf_counter_ns() - t0) * 1e-3 / (reps * B)


def memory_read_gb_s(n_bytes: int = 256 * 2**20, reps: int = 3) -> float:
    """What one core reads from memory here: ``torch.sum`` over ``n_bytes`` of float32, the
    best of ``reps`` [GB/s] (the bound of a step that reads every stream's cache)."""
    x = torch.ones(n_bytes // 4)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter_ns()
        x.sum()
        best = min(best, time.perf_counter_ns() - t0)
    return n_bytes / best


def summary(ms: np.ndarray) -> dict:
    return {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
            "mean": float(ms.mean()), "n": int(len(ms))}


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.latency", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=str(DEFAULT_MODEL), help="TorchScript meta-filter")
    ap.add_argument("--steps", type=int, default=2000, help="samples streamed per backend")
    ap.add_argument("--test-set", help="SPEC 4 experiment set (default: simulate one)")
    ap.add_argument("--instance", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulated experiment")
    ap.add_argument("--json", help="write the results here as well as to stdout")
    ap.add_argument("--no-full-window", action="store_true",
                    help="skip the (slow) full-window recompute")
    ap.add_argument("--compare-model", help="time this model's batched step too, same run")
    args = ap.parse_args()
    torch.set_num_threads(1)
    exp = (load_experiment(args.test_set, args.instance, args.steps) if args.test_set
           else nominal_experiment(args.steps, args.seed))
    engine = load_meta_filter(Path(args.model), max_streams=max(BATCH_SIZES) + 1)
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
                    "torch_threads": torch.get_num_threads(),
                    "memory_read_gb_s": memory_read_gb_s()},
        "latency_ms": results,
    }
    if "meta_filter_full_window" in results:
        out["streaming_speedup_mean"] = (results["meta_filter_full_window"]["mean"]
                                         / results["meta_filter"]["mean"])
    out["batched_step"] = batched_report(engine, args.model, exp)
    try:
        bf16 = load_meta_filter(Path(args.model), max_streams=max(BATCH_SIZES) + 1,
                                kv_bf16=True)
    except ValueError as exc:  # a file exported before the bfloat16 cache
        out["kv_cache_bf16"] = {"error": str(exc)}
    else:
        out["kv_cache_bf16"] = {
            "agreement_with_float32": kv_cache_agreement(engine, bf16, exp["u"], exp["y"]),
            "ab": batched_ab({"float32": engine, "bfloat16": bf16}, exp["u"], exp["y"]),
            "batched_step": batched_cost(bf16, exp["u"], exp["y"])}
    if args.compare_model:
        other = load_meta_filter(Path(args.compare_model), max_streams=max(BATCH_SIZES) + 1)
        out["batched_step_compared"] = {
            "model": args.compare_model,
            "ab": batched_ab({"model": engine, "compared": other}, exp["u"], exp["y"]),
            "rebuild": {"model": rebuild_cost(engine, exp["u"], exp["y"]),
                        "compared": rebuild_cost(other, exp["u"], exp["y"])}}
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
