"""The cost of access keys (SPEC 7): HTTP samples/s with keys on over keys off (JSON).

    python -m benchmarks.keys --rounds 16 --seconds 6 --control --json keys.json
    python -m benchmarks.load --backends ekf --keys both --keys-rounds 16 --no-zenoh

Why fresh processes each round. On the 2-core development machine one service process runs
steadily faster or slower than another started with the same settings, by up to 20 % over
a whole run (the threads' placement and the GIL's hand-offs between the event loop and the
worker settle differently in each process). A pair kept for the whole run measures that
pair, not the keys. So each round starts a fresh pair,
the service without keys and the one with a keys file (the same settings otherwise, Zenoh on
in both; the first to start alternates), runs one wrk leg on each (the first to run
alternates), and stops both. A round gives one ratio; the result is the **median of the
rounds' ratios** with a bootstrap 95 % interval (seeded).

``--control`` interleaves an A/A round after each keys round: the same, but the second
service has no keys file either (requests carry the same header, which a keyless loopback
service ignores, so they are the same bytes). Its ratios are the noise floor of this
machine and method: a keys ratio inside the control's spread is no cost this method can
see. Beside them, ``auth_check_us``: the access check of one request (a file of 100 keys),
in this process, and its share of a keys-off request.

Each leg also reads the server's CPU time (``/proc/PID/stat``): a saturated server (CPU
time near the leg's length) means a difference in samples/s is one in the service's cost
per sample, not in what the load generator left it.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from benchmarks.harness import ROOT, Uvicorn, emit, service_env, start_service
from benchmarks.wrk import bench_http


def bootstrap_median(values: list[float], seed: int = 0, n: int = 10000) -> list[float]:
    """A 95 % percentile-bootstrap interval of the median of ``values``."""
    v = np.asarray(values, dtype=float)
    if len(v) < 2:
        return [float(v[0]), float(v[0])] if len(v) else [float("nan")] * 2
    rng = np.random.default_rng(seed)
    medians = np.median(rng.choice(v, size=(n, len(v)), replace=True), axis=1)
    return [float(q) for q in np.quantile(medians, [0.025, 0.975])]


def summary(rounds: list[dict]) -> dict:
    """The ratios of a series of rounds (``b`` over ``a``): median, interval, spread."""
    rate = [r["b"]["samples_per_s"] / r["a"]["samples_per_s"] for r in rounds]
    cpu = [r["a"]["server_cpu_us_per_sample"] / r["b"]["server_cpu_us_per_sample"]
           for r in rounds]
    return {"rounds": len(rounds), "median": float(np.median(rate)),
            "median_ci95": bootstrap_median(rate),
            "geometric_mean": float(np.exp(np.mean(np.log(rate)))),
            "min": float(min(rate)), "max": float(max(rate)),
            "per_round": rate,
            # the same by the servers' CPU time per sample (where both are saturated)
            "by_server_cpu_median": float(np.median(cpu)), "by_server_cpu_per_round": cpu}


def run_round(start_a, start_b, leg, r: int) -> dict:
    """One round: a fresh pair (``a`` and ``b``; the first to start and the first to run
    alternate with ``r``), one leg each, both stopped."""
    starts = (start_a, start_b) if r % 2 == 0 else (start_b, start_a)
    with ThreadPoolExecutor(2) as pool:  # the two start side by side: half the waiting
        first, second = pool.submit(starts[0]), pool.submit(starts[1])
        pair = [first.result(), second.result()]
    servers: dict[str, Uvicorn] = dict(zip("ab" if r % 2 == 0 else "ba", pair, strict=True))
    try:
        out = {}
        for name in ("ab" if r % 2 == 0 else "ba"):
            out[name] = leg(servers[name], name)
        return out
    finally:
        for s in servers.values():
            s.stop()


def cost_of_keys(backend: str, rounds: int, seconds: float, wrk_threads: int, env: dict,
                 control: bool = False, client_cpus: set[int] | None = None,
                 service_cpus: set[int] | None = None, log_dir: Path | None = None,
                 label: str = "keys") -> dict:
    """The keys series (``a``: no keys, ``b``: a keys file) and, with ``control``, the A/A
    series interleaved with it; see the module docstring."""
    from service.access.keyfile import Role, add_key

    tmp = Path(log_dir or tempfile.mkdtemp(prefix="evap-keys-"))
    key = add_key(tmp / "keys.txt", "bench", Role.writer)
    keyed_env = {**env, "EVAP_API_KEYS": str(tmp / "keys.txt")}

    def starter(e):
        return lambda: start_service(tmp, cpus=service_cpus, EVAP_ZENOH="on", **e)

    series = {"keys": (starter(env), starter(keyed_env))}
    if control:
        series["control"] = (starter(env), starter(env))
    done: dict[str, list[dict]] = {name: [] for name in series}
    for r in range(rounds):
        for name, (start_a, start_b) in series.items():
            def leg(server: Uvicorn, which: str, name=name, r=r) -> dict:
                print(f"{label}: {name} round {r + 1}/{rounds}, leg {which}: wrk for "
                      f"{seconds:g} s ...", file=sys.stderr)
                return bench_http(server.url, backend, seconds, wrk_threads, key, client_cpus,
                                  server.proc.pid)
            done[name].append(run_round(start_a, start_b, leg, r))
    out = {"keys_on_over_off": summary(done["keys"])}
    if control:
        out["control_b_over_a"] = summary(done["control"])
    check = auth_check_us(tmp / "keys-100.txt")
    off_rate = float(np.median([r["a"]["samples_per_s"] for r in done["keys"]]))
    out.update({"auth_check_us": check,
                # what the check adds to one request, as a share of a keys-off request's time
                "auth_check_share_of_request": (check["keys_on"] - check["keys_off"]) * 1e-6
                * off_rate,
                "samples_per_s_median_keys_off": off_rate,
                "samples_per_s_median_keys_on": float(np.median(
                    [r["b"]["samples_per_s"] for r in done["keys"]])),
                "seconds_per_leg": seconds,
                "legs": {name: [{k: {f: leg[f] for f in ("samples_per_s", "p50_ms", "p99_ms",
                                                          "non_2xx", "server_cpu_s",
                                                          "server_cpu_us_per_sample")}
                                  for k, leg in rnd.items()} for rnd in rs]
                         for name, rs in done.items()},
                "wrk_command": done["keys"][0]["a"]["command"] if done["keys"] else None})
    return out


def auth_check_us(key_file: Path, n: int = 20000) -> dict:
    """The access check of one sample request (:func:`service.access.authorize` on its ASGI
    scope, as the fast path runs it), in this process: keys off (a loopback client) and on
    (a bearer key of ``key_file``, a new file of 100 keys), in microseconds per call."""
    from service.access import Access, Role, authorize
    from service.access.keyfile import add_key

    keys = [add_key(key_file, f"t{i}", Role.writer) for i in range(100)]
    scope = {"type": "http", "method": "POST", "client": ("127.0.0.1", 50000),
             "path": "/sessions/s/samples", "headers": [(b"host", b"127.0.0.1"),
                                                         (b"content-type", b"application/json")]}
    keyed = {**scope, "headers": [*scope["headers"],
                                  (b"authorization", f"Bearer {keys[57]}".encode())]}
    out = {}
    for mode, access, sc in (("keys_off", Access(), scope), ("keys_on", Access(key_file), keyed)):
        authorize(sc, access, Role.writer)  # warm
        best = float("inf")
        for _ in range(5):  # the best of five: the check's own cost, not the machine's noise
            t0 = time.perf_counter()
            for _ in range(n):
                authorize(sc, access, Role.writer)
            best = min(best, (time.perf_counter() - t0) / n)
        out[mode] = best * 1e6
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.keys", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backend", default="ekf", choices=("ekf", "ekf_augmented", "meta_filter"))
    ap.add_argument("--model", default=str(ROOT / "models" / "meta_filter.pt"))
    ap.add_argument("--rounds", type=int, default=16, help="fresh pairs (default: %(default)s)")
    ap.add_argument("--seconds", type=float, default=6.0, help="wrk duration per leg")
    ap.add_argument("--wrk-threads", type=int, default=2)
    ap.add_argument("--control", action="store_true",
                    help="interleave A/A rounds (two keyless services): the noise floor")
    ap.add_argument("--microbatch-ms", default="2")
    ap.add_argument("--threads", default="1", help="EVAP_THREADS (torch) of the services")
    ap.add_argument("--json", default=None, help="write the results here too")
    a = ap.parse_args(argv)
    if a.rounds < 1:
        ap.error("--rounds must be at least 1")
    out = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                       "python": platform.python_version(), "loadavg_before": os.getloadavg()},
           "backend": a.backend,
           **cost_of_keys(a.backend, a.rounds, a.seconds, a.wrk_threads,
                          service_env(a.backend, a.model, a.microbatch_ms, a.threads),
                          control=a.control)}
    out["machine"]["loadavg_after"] = os.getloadavg()
    emit(out, a.json)
    return out


if __name__ == "__main__":
    main()
