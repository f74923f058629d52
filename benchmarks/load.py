"""Load benchmark of the service: HTTP throughput with wrk, Zenoh throughput, p50/p99 (JSON).

    python -m benchmarks.load --backends ekf,meta_filter --seconds 15 --json load.json

For each backend it starts ``uvicorn service.app:app`` on 127.0.0.1 (free ports, Zenoh peer on
loopback, multicast off), then:

- HTTP: creates 64 sessions and runs ``wrk`` (Debian's package; installed with apt if missing)
  with 64 connections and a Lua script that posts one-sample bodies round robin over the 64
  sessions; reports requests/s, latency p50/p99 (wrk's), non-2xx responses and the samples
  the service counted as applied.
- Zenoh: creates 64 fresh sessions over REST (with the backend under test), a publisher peer
  on loopback (blocking congestion control) pushes samples round robin for all of them and
  counts the ``evap/<id>/x_hat`` estimates that come back (each checked to be the next k of
  its session) and the ``evap/<id>/error`` messages; reports samples/s, put-to-estimate
  latency p50/p99 and the estimates lost. Two modes, side by side: *windowed* (at most
  ``--zenoh-window`` samples in flight, one run) and *burst* (no window: every sample
  published as fast as the peer can, ``--burst-runs`` runs, each with fresh sessions).
  Each burst follows one of :mod:`benchmarks.trivial_zenoh` (a peer that parses each sample
  and answers a constant, running beside the service): ``over_trivial_per_run`` is each
  burst's rate over its neighbour's, ``median_over_trivial`` their median.

Each HTTP leg follows a wrk run of the same length on :mod:`benchmarks.trivial_app` (parse a
sample, answer a constant): ``over_trivial``. The machine's pace drifts within seconds on a
shared host, so each ratio is taken between neighbours in time.

Each backend runs in each of ``--configs``: ``defaults``, the service as a user starts it (the
SQLite state store on, access keys on: every request carries ``Authorization: Bearer``), and
``lean`` (state store off, no keys). ``summary`` holds the ratios of every backend and
configuration.

The cost of access keys (SPEC 7): ``--keys on`` runs the HTTP legs against a service with a
keys file (every request carries ``Authorization: Bearer``). ``--keys both`` runs
:mod:`benchmarks.keys` first, its ``--keys-rounds`` rounds of a fresh pair of services (without
keys and with, the same settings otherwise) and, with ``--keys-control``, the A/A rounds that
show the method's noise floor; its result is ``http_keys`` (``keys_on_over_off``: the median of
the rounds' ratios, with a bootstrap 95 % interval). The Zenoh legs run on the service without
keys (HTTP keys play no part there). ``--pin`` runs the services on CPU 0 and wrk on CPU 1.

    python -m benchmarks.load --backends ekf --keys both --keys-rounds 16 --seconds 6 \
        --keys-control --no-zenoh

The meta-filter needs a model: ``--model`` (default the shipped ``models/meta_filter.pt``);
if it is missing, an untrained model of ``--preset`` (the shipped architecture) is exported
to a temp file: timings depend on the architecture, not on the weights. Timings on a shared
machine say what the machine gave this run; the JSON records the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import httpx
import numpy as np

from benchmarks.harness import (
    ROOT,
    emit,
    free_port,
    pinned,
    service_env,
    start_service,
    stop_process,
    wait_for,
)
from benchmarks.keys import cost_of_keys
from benchmarks.wrk import N_SESSIONS, bench_baseline, bench_http, sample_bodies
from service.zenoh.config import client_config


class EstimateCounter:
    """The peer's side of a Zenoh run: which estimate of which session came back when, in
    order or not, and the error messages. The subscriber callbacks only queue; one consumer
    thread does the rest."""

    def __init__(self, ids: list[str], per_session: int):
        self.index = {sid: i for i, sid in enumerate(ids)}
        self.got_at = np.full((len(ids), per_session), np.nan)
        self.next_k = [0] * len(ids)
        self.received = self.out_of_order = 0
        self.errors: list[dict] = []
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.total = len(ids) * per_session
        self.done = threading.Event()
        threading.Thread(target=self._consume, daemon=True).start()

    def on_message(self, s) -> None:  # Zenoh thread: never blocks
        self.inbox.put((time.perf_counter(), str(s.key_expr), s.payload.to_bytes()))

    def _consume(self) -> None:
        while (item := self.inbox.get()) is not None:
            t, key, payload = item
            _, sid, topic = key.split("/")
            i = self.index.get(sid)
            if i is None:
                continue
            msg = json.loads(payload)
            if topic == "error":
                self.errors.append(msg)
                continue
            k = msg["k"]
            self.out_of_order += k != self.next_k[i]
            self.next_k[i] = k + 1
            self.got_at[i, k] = t
            self.received += 1
            if self.received == self.total:
                self.done.set()

    def stop(self) -> None:
        self.inbox.put(None)


def _auth(key: str | None) -> dict:
    return {"Authorization": f"Bearer {key}"} if key else {}


def _subscriber_known(z, url: str, bodies: list[str], key: str | None = None) -> None:
    """Return once the service publishes to this peer: an estimate of a probe session, fed
    over HTTP, came back (what it publishes before it knows the subscriber goes nowhere)."""
    with httpx.Client(base_url=url, timeout=30.0, headers=_auth(key)) as http:
        probe = http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
        seen = threading.Event()
        sub = z.declare_subscriber(f"evap/{probe}/x_hat", lambda s: seen.set())
        wait_for(lambda: http.post(f"/sessions/{probe}/samples", json=json.loads(bodies[0]))
                 and seen.wait(0.2), what="the probe estimate")
        sub.undeclare()
        http.delete(f"/sessions/{probe}")


def _trivial_known(z) -> None:
    """Return once the trivial estimator answers this peer: a probe sample's estimate came
    back (its first publications may go out before it knows the subscriber)."""
    seen = threading.Event()
    sub = z.declare_subscriber("evap/probe/x_hat", lambda s: seen.set())
    body = json.dumps(sample_bodies(1, seed=0)[0])
    wait_for(lambda: z.put("evap/probe/samples", body) or seen.wait(0.2),
             what="the trivial estimator's probe estimate")
    sub.undeclare()


def zenoh_run(z, url: str | None, backend: str, per_session: int, window: int | None,
              bodies: list[str], timeout_s: float = 120.0, key: str | None = None) -> dict:
    """One run: fresh sessions over REST, every sample published, the estimates counted.
    ``window``: at most that many samples in flight; None: a burst, no waiting at all.
    ``url`` None: the trivial estimator (:mod:`benchmarks.trivial_zenoh`), fresh ids of its
    own, no REST."""
    import zenoh

    if url is None:
        ids = [uuid.uuid4().hex for _ in range(N_SESSIONS)]
    else:
        with httpx.Client(base_url=url, timeout=30.0, headers=_auth(key)) as http:
            ids = [http.post("/sessions", json={"backend": backend}).json()["session_id"]
                   for _ in range(N_SESSIONS)]
    counter = EstimateCounter(ids, per_session)
    subs = [z.declare_subscriber(f"evap/*/{topic}", counter.on_message)
            for topic in ("x_hat", "error")]
    pubs = [z.declare_publisher(f"evap/{sid}/samples",
                                congestion_control=zenoh.CongestionControl.BLOCK) for sid in ids]
    wait_for(lambda: all(p.matching_status.matching for p in pubs), what="matching")
    sent_at = np.zeros((N_SESSIONS, per_session))
    t0 = time.perf_counter()
    n = 0
    for k in range(per_session):
        for i, pub in enumerate(pubs):
            while window is not None and n - counter.received >= window:
                time.sleep(0.0002)
            sent_at[i, k] = time.perf_counter()
            pub.put(bodies[n % len(bodies)])
            n += 1
    complete = counter.done.wait(timeout=timeout_s)
    if not complete:
        time.sleep(2.0)  # a straggler is late, not lost: give the errors time to arrive too
    for x in subs + pubs:
        x.undeclare()
    counter.stop()
    if url is not None:
        with httpx.Client(base_url=url, timeout=30.0, headers=_auth(key)) as http:
            for sid in ids:
                http.delete(f"/sessions/{sid}")
    got = np.isfinite(counter.got_at)
    lat = (counter.got_at - sent_at)[got] * 1e3
    return {"samples_per_s": float(got.sum() / (np.nanmax(counter.got_at) - t0)),
            "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
            "sent": n, "received": int(got.sum()), "lost": int(n - got.sum()),
            "out_of_order": counter.out_of_order, "error_messages": len(counter.errors),
            "complete": bool(complete)}


def _bursts(bursts: list[dict], per_session: int) -> dict:
    rates = [r["samples_per_s"] for r in bursts]
    return {"sessions": N_SESSIONS, "samples_per_session": per_session, "runs": len(bursts),
            "lost_per_run": [r["lost"] for r in bursts],
            "out_of_order_per_run": [r["out_of_order"] for r in bursts],
            "samples_per_s_min": min(rates, default=None),
            "samples_per_s_median": float(np.median(rates)) if rates else None,
            "all_complete_in_order": all(r["lost"] == 0 and r["out_of_order"] == 0
                                         for r in bursts),
            "each_run": bursts}


class TrivialZenoh:
    """:mod:`benchmarks.trivial_zenoh` (parse, answer a constant) in a process of its own and
    a peer of this process connected to it: the ceiling a Zenoh peer and Python give on this
    machine, measured burst by burst beside the service's."""

    def __init__(self, log_dir: Path, cpus: set[int] | None = None):
        import zenoh

        endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.z = None
        self._log = (log_dir / "trivial_zenoh.log").open("wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.trivial_zenoh", "--listen", endpoint], cwd=ROOT,
            env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=subprocess.PIPE,
            stderr=self._log, preexec_fn=pinned(cpus))
        try:
            if self.proc.stdout.readline().strip() != b"ready":
                raise RuntimeError(f"benchmarks.trivial_zenoh did not start (exit "
                                   f"{self.proc.poll()}); see {self._log.name}")
            self.z = zenoh.open(client_config([endpoint], mode="peer"))
            _trivial_known(self.z)
        except BaseException:
            self.close()
            raise

    def burst(self, per_session: int, bodies: list[str]) -> dict:
        return zenoh_run(self.z, None, "trivial", per_session, None, bodies)

    def close(self) -> None:
        if self.z is not None:
            self.z.close()
        stop_process(self.proc, 10.0)
        self._log.close()


def bench_zenoh(url: str, endpoint: str, backend: str, per_session: int, window: int,
                burst_runs: int, key: str | None = None,
                trivial: TrivialZenoh | None = None) -> dict:
    """One windowed run, then ``burst_runs`` bursts; with ``trivial``, each burst follows one of
    the trivial estimator's (the machine's pace drifts within seconds here: a ratio is taken
    between neighbours, and its median reported)."""
    import zenoh

    bodies = [json.dumps(b) for b in sample_bodies(512, seed=2)]
    bursts, trivials = [], []
    with zenoh.open(client_config([endpoint], mode="peer")) as z:
        _subscriber_known(z, url, bodies, key)
        windowed = zenoh_run(z, url, backend, per_session, window, bodies, key=key)
        for _ in range(burst_runs):
            if trivial is not None:
                trivials.append(trivial.burst(per_session, bodies))
            bursts.append(zenoh_run(z, url, backend, per_session, None, bodies, key=key))
    out = {"windowed": {**windowed, "sessions": N_SESSIONS, "samples_per_session": per_session,
                        "window": window},
           "burst": _bursts(bursts, per_session)}
    if trivials:
        ratios = [b["samples_per_s"] / t["samples_per_s"]
                  for b, t in zip(bursts, trivials, strict=True)]
        out["burst"].update(over_trivial_per_run=ratios,
                            median_over_trivial=float(np.median(ratios)))
        out["trivial_burst"] = _bursts(trivials, per_session)
    return out


# The configurations a run compares (``--configs``): the service as a user starts it, and
# without what it spends beside estimation.
CONFIGS = {"defaults": {"state": True, "keys": True}, "lean": {"state": False, "keys": False}}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.load", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backends", default="ekf,meta_filter")
    ap.add_argument("--model", default=str(ROOT / "models" / "meta_filter.pt"))
    ap.add_argument("--preset", default="cpu", help="untrained stand-in if --model is missing")
    ap.add_argument("--seconds", type=float, default=15.0, help="wrk duration per backend")
    ap.add_argument("--wrk-threads", type=int, default=2)
    ap.add_argument("--zenoh-samples", type=int, default=200, help="per session")
    ap.add_argument("--zenoh-window", type=int, default=1024,
                    help="samples in flight at most (the windowed run)")
    ap.add_argument("--burst-runs", type=int, default=10, help="Zenoh bursts (no window)")
    ap.add_argument("--no-http", action="store_true", help="skip the HTTP legs (wrk)")
    ap.add_argument("--no-zenoh", action="store_true", help="skip the Zenoh legs")
    ap.add_argument("--configs", default="defaults,lean",
                    help="service configurations, each run in turn: defaults (as a user starts "
                         "it: SQLite state store on, access keys on) and lean (state store "
                         "off, no keys)")
    ap.add_argument("--keys", choices=("off", "on", "both"), default=None,
                    help="off/on: every configuration without access keys or with them; both: "
                         "the cost of keys, rounds of a fresh pair (benchmarks.keys)")
    ap.add_argument("--keys-rounds", type=int, default=16,
                    help="--keys both: rounds of a fresh pair (default: %(default)s)")
    ap.add_argument("--keys-control", action="store_true",
                    help="--keys both: interleave A/A rounds (the noise floor)")
    ap.add_argument("--pin", action="store_true",
                    help="services on CPU 0 only, wrk on CPU 1 only (a 2-core machine: the "
                         "legs then do not share a core's scheduling with the load generator)")
    ap.add_argument("--microbatch-ms", default="2")
    ap.add_argument("--threads", default="1", help="EVAP_THREADS (torch) of the service")
    ap.add_argument("--kv-cache", default="float32",
                    help="EVAP_KV_CACHE of the meta_filter runs, comma-separated: one run each "
                         "(float32 is reported as meta_filter, others as meta_filter@DTYPE)")
    ap.add_argument("--json", default=None, help="write the results here too")
    a = ap.parse_args(argv)
    a.pin = {"service": {0}, "client": {1}} if a.pin else {}
    a.configs = [c.strip() for c in a.configs.split(",") if c.strip()]
    unknown = sorted(set(a.configs) - set(CONFIGS))
    if unknown:
        ap.error(f"--configs: unknown {', '.join(unknown)}; choose from {', '.join(CONFIGS)}")

    model, model_note = Path(a.model), "shipped"
    tmp = Path(tempfile.mkdtemp(prefix="evap-load-"))
    backends = [b.strip() for b in a.backends.split(",") if b.strip()]
    if "meta_filter" in backends and not model.is_file():
        from training.export import export_untrained

        model = export_untrained(tmp / f"untrained-{a.preset}.pt", preset=a.preset)
        model_note = f"untrained stand-in, preset {a.preset!r} (shipped model missing)"
    out = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                       "python": platform.python_version(),
                       "loadavg_before": os.getloadavg()},
           "model": {"path": str(model), "note": model_note},
           "settings": {"EVAP_MICROBATCH_MS": a.microbatch_ms, "EVAP_THREADS": a.threads,
                        "keys": a.keys,
                        "pinned": {k: sorted(v) for k, v in a.pin.items()} or None},
           "backends": {}}
    trivial = None if a.no_zenoh else TrivialZenoh(tmp, a.pin.get("service"))
    try:
        _run_backends(a, out, backends, model, tmp, trivial)
    finally:
        if trivial is not None:
            trivial.close()
    out["machine"]["loadavg_after"] = os.getloadavg()
    emit(out, a.json)
    return out


def _run_backends(a, out: dict, backends: list[str], model: Path, tmp: Path,
                  trivial: TrivialZenoh | None) -> None:
    kv_caches = [kv.strip() for kv in a.kv_cache.split(",") if kv.strip()]
    runs = [(backend, kv) for backend in backends
            for kv in (kv_caches if backend == "meta_filter" else ["float32"])]
    configs = a.configs
    from service.access.keyfile import Role, add_key

    key = add_key(tmp / "keys.txt", "bench", Role.writer)
    out["summary"] = {}
    for backend, kv_cache in runs:
        label = backend if kv_cache == "float32" else f"{backend}@{kv_cache}"
        env = {**service_env(backend, str(model), a.microbatch_ms, a.threads),
               "EVAP_KV_CACHE": kv_cache}
        cpus = a.pin.get("service")
        res, summary = {}, {}
        if not a.no_http and a.keys == "both":  # fresh pairs of its own, before the rest
            res["http_keys"] = cost_of_keys(backend, a.keys_rounds, a.seconds, a.wrk_threads,
                                            env, control=a.keys_control,
                                            client_cpus=a.pin.get("client"), service_cpus=cpus,
                                            log_dir=tmp, label=label)
        if a.no_zenoh and (a.no_http or a.keys == "both"):
            out["backends"][label] = res
            continue
        for config in configs:
            keys_on = CONFIGS[config]["keys"] if a.keys in (None, "both") else a.keys == "on"
            state = (f"sqlite:///{tmp.resolve() / f'{label}-{config}.sqlite'}"
                     if CONFIGS[config]["state"] else "off")
            # Zenoh on (it publishes every estimate); keys on: the keys file
            server = start_service(tmp, cpus=cpus, EVAP_ZENOH="on", **env, EVAP_STATE=state,
                                   **({"EVAP_API_KEYS": str(tmp / "keys.txt")} if keys_on
                                      else {}))
            leg, summary[config] = {"state": state.split(":")[0], "keys": keys_on}, {}
            try:
                if not a.no_http and a.keys != "both":
                    # the trivial endpoint right before, as its neighbour in time
                    print(f"{label} ({config}): the trivial FastAPI endpoint, then the service, "
                          f"with wrk for {a.seconds:g} s each ...", file=sys.stderr)
                    base = bench_baseline(a.seconds, a.wrk_threads, tmp, a.pin)
                    leg["http"] = h = bench_http(server.url, backend, a.seconds, a.wrk_threads,
                                                 key if keys_on else None, a.pin.get("client"))
                    h["trivial_endpoint_requests_per_s"] = base["requests_per_s"]
                    h["over_trivial"] = h["samples_per_s"] / base["requests_per_s"]
                    summary[config]["http_over_trivial"] = h["over_trivial"]
                if not a.no_zenoh:
                    print(f"{label} ({config}): Zenoh, {N_SESSIONS} x {a.zenoh_samples} "
                          f"samples, windowed and {a.burst_runs} bursts ...", file=sys.stderr)
                    leg["zenoh"] = z = bench_zenoh(server.url, server.zenoh_endpoint, backend,
                                                   a.zenoh_samples, a.zenoh_window,
                                                   a.burst_runs, key if keys_on else None,
                                                   trivial)
                    b = z["burst"]
                    summary[config]["zenoh_burst_median_over_trivial"] = b["median_over_trivial"]
                    summary[config]["zenoh_burst_all_complete_in_order"] = (
                        b["all_complete_in_order"])
            finally:
                server.stop()
            res[config] = leg
        out["backends"][label] = res
        out["summary"][label] = summary


if __name__ == "__main__":
    main()
