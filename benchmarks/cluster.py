"""Replicas behind a Zenoh router (SPEC 9): throughput, latency, forwarding, failover (JSON).

    python -m benchmarks.cluster --replicas 1,2,3 --json cluster.json

Starts, on 127.0.0.1: Debian's ``redis-server`` (the shared store, no persistence), one
``python -m service.router`` and, for each count of ``--replicas``, that many EKF replicas
(``EVAP_REPLICA_ID=r1..``, client mode, a Redis database of their own), waits until their
views agree, and measures, one after the other:

- ``zenoh``: ``--sessions`` sessions streamed by a Zenoh client of the router, at most
  ``--window`` samples in flight: samples/s and sample-to-estimate p50/p99;
- ``http``: ``--clients`` closed-loop HTTP clients, each posting one sample at a time to a
  session of its own, through a replica chosen round robin (so that, with several, most
  requests are forwarded to the owner): samples/s and p50/p99;
- ``forwarding`` (2 replicas or more): the same single-sample request sent sequentially to a
  session's owner and to another replica, p50 of each and the difference;
- ``failover`` (2 or more): the sessions streamed at ``--rate`` rounds/s over Zenoh, one
  replica SIGKILLed; per session it owned, the time from the kill to its next estimate (from
  the new owner): median and max.

On 2 cores the replicas, the router, Redis and this load generator share the machine: more
replicas cannot make more CPU, so samples/s stays near one replica's (the physical limit
would be 2x with two cores to spare). The figures say what the machine gave this run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import zenoh

from benchmarks.harness import ROOT, emit, free_port, start_service, wait_for
from service.cluster.ownership import owner
from service.zenoh.config import client_config

REDIS = shutil.which("redis-server") or "/usr/bin/redis-server"
U_S, Y_S = [191.713, 215.888], [50.5]


def start_redis(tmp: Path) -> tuple[subprocess.Popen, int]:
    import redis

    port = free_port()
    proc = subprocess.Popen([REDIS, "--port", str(port), "--bind", "127.0.0.1", "--save", "",
                             "--appendonly", "no", "--dir", str(tmp)],
                            stdout=(tmp / "redis.log").open("wb"), stderr=subprocess.STDOUT)
    client = redis.Redis(port=port, socket_connect_timeout=1)

    def up() -> bool:
        try:
            return bool(client.ping())
        except redis.RedisError:
            return False

    wait_for(up, 30, "redis-server")
    return proc, port


def start_router(tmp: Path, endpoint: str) -> subprocess.Popen:
    log = tmp / "router.log"
    proc = subprocess.Popen([sys.executable, "-m", "service.router", "--listen", endpoint],
                            cwd=ROOT, stdout=log.open("wb"), stderr=subprocess.STDOUT)
    wait_for(lambda: "listening on" in log.read_text(), 30, "the router")
    return proc


def cluster_view(url: str) -> dict | None:
    try:
        return httpx.get(url + "/readyz", timeout=5).json().get("cluster")
    except (httpx.HTTPError, ValueError):
        return None


def settled(servers: dict, ids: set[str]) -> bool:
    for srv in servers.values():
        c = cluster_view(srv.url)
        if c is None or set(c["members"]) != ids or not c["ready"] or c["taking"]:
            return False
    return True


def sample(rng: np.random.Generator) -> dict:
    return {"u": [U_S[0] + rng.normal(0, 3), U_S[1] + rng.normal(0, 3)],
            "y": [Y_S[0] + rng.normal(0, 0.5)]}


class ZenohPlant:
    """A Zenoh client of the router: publishers per session, estimates timed on arrival."""

    def __init__(self, endpoint: str, sids: list[str]):
        self.z = zenoh.open(client_config([endpoint]))
        self.lock = threading.Lock()
        self.got: dict[str, list[tuple[float, int]]] = {s: [] for s in sids}
        self.received = 0
        self.sub = self.z.declare_subscriber("evap/*/x_hat", self._on)
        self.pubs = {s: self.z.declare_publisher(
            f"evap/{s}/samples", congestion_control=zenoh.CongestionControl.BLOCK)
            for s in sids}

    def _on(self, s) -> None:
        msg = json.loads(s.payload.to_bytes())
        with self.lock:
            if msg["session_id"] in self.got:
                self.got[msg["session_id"]].append((time.perf_counter(), msg["k"]))
                self.received += 1

    def close(self) -> None:
        self.sub.undeclare()
        for p in self.pubs.values():
            p.undeclare()
        self.z.close()


def bench_zenoh(plant: ZenohPlant, sids: list[str], per_session: int, window: int,
                seed: int) -> dict:
    rng = np.random.default_rng(seed)
    bodies = [json.dumps(sample(rng)) for _ in range(256)]
    start = plant.received
    sent_at: dict[tuple[str, int], float] = {}
    base = {s: len(plant.got[s]) for s in sids}
    t0 = time.perf_counter()
    n = 0
    for k in range(per_session):
        for s in sids:
            while n - (plant.received - start) >= window:
                time.sleep(0.0002)
            sent_at[(s, base[s] + k)] = time.perf_counter()
            plant.pubs[s].put(bodies[n % len(bodies)])
            n += 1
    wait_for(lambda: plant.received - start >= n, 120, "every estimate")
    lat, last = [], 0.0
    with plant.lock:
        for s in sids:
            for i, (t, _) in enumerate(plant.got[s][base[s]:]):
                lat.append(t - sent_at[(s, base[s] + i)])
                last = max(last, t)
    lat_ms = np.array(lat) * 1e3
    return {"sessions": len(sids), "samples": n, "samples_per_s": n / (last - t0),
            "p50_ms": float(np.percentile(lat_ms, 50)), "p99_ms": float(np.percentile(lat_ms, 99))}


async def _http_load(urls: list[str], sids: list[str], seconds: float, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    bodies = [json.dumps(sample(rng)) for _ in range(256)]
    lat: list[float] = []
    errors = timeouts = 0
    stop = time.perf_counter() + seconds
    headers = {"content-type": "application/json"}

    async def client(i: int, http: httpx.AsyncClient) -> None:
        nonlocal errors, timeouts
        url, sid = urls[i % len(urls)], sids[i]
        n = 0
        while time.perf_counter() < stop:
            t = time.perf_counter()
            try:
                r = await http.post(f"{url}/sessions/{sid}/samples", content=bodies[n % 256],
                                    headers=headers)
            except httpx.TimeoutException:  # counted: a request with no answer in 10 s
                timeouts += 1
                continue
            finally:
                n += 1
            if r.status_code == 200:
                lat.append(time.perf_counter() - t)
            else:
                errors += 1

    limits = httpx.Limits(max_connections=len(sids) + 4)
    async with httpx.AsyncClient(timeout=10.0, limits=limits) as http:
        t0 = time.perf_counter()
        await asyncio.gather(*(client(i, http) for i in range(len(sids))))
        wall = time.perf_counter() - t0
    lat_ms = np.array(lat) * 1e3
    return {"clients": len(sids), "samples_per_s": len(lat) / wall, "non_2xx": errors,
            "timeouts": timeouts,
            "p50_ms": float(np.percentile(lat_ms, 50)), "p99_ms": float(np.percentile(lat_ms, 99))}


def bench_forwarding(servers: dict, sids: list[str], n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    ids = sorted(servers)
    direct, forwarded = [], []
    with httpx.Client(timeout=30.0) as http:
        for i in range(n):
            sid = sids[i % len(sids)]
            own = owner(sid, ids)
            other = next(r for r in ids if r != own)
            for rid, out in ((own, direct), (other, forwarded)):
                t = time.perf_counter()
                r = http.post(f"{servers[rid].url}/sessions/{sid}/samples", json=sample(rng))
                if r.status_code == 200:
                    out.append(time.perf_counter() - t)
    d, f = np.median(direct) * 1e3, np.median(forwarded) * 1e3
    return {"requests_each": n, "direct_p50_ms": float(d), "forwarded_p50_ms": float(f),
            "overhead_ms": float(f - d)}


def bench_failover(plant: ZenohPlant, servers: dict, sids: list[str], rate: float,
                   seed: int) -> dict:
    rng = np.random.default_rng(seed)
    ids = sorted(servers)
    victim = ids[-1]
    moved = [s for s in sids if owner(s, ids) == victim]
    stop = threading.Event()

    def stream() -> None:
        while not stop.is_set():
            t = time.perf_counter()
            for s in sids:
                plant.pubs[s].put(json.dumps(sample(rng)))
            time.sleep(max(0.0, 1 / rate - (time.perf_counter() - t)))

    th = threading.Thread(target=stream)
    th.start()
    time.sleep(2.0)  # steady streaming first
    t_kill = time.perf_counter()
    servers[victim].proc.send_signal(signal.SIGKILL)
    servers[victim].proc.wait(10)

    def answered_again() -> bool:
        with plant.lock:
            return all(any(t > t_kill for t, _ in plant.got[s]) for s in moved)

    try:
        wait_for(answered_again, 60, "every moved session answered again")
    finally:
        stop.set()
        th.join()
    with plant.lock:
        again = [min(t for t, _ in plant.got[s] if t > t_kill) - t_kill for s in moved]
    del servers[victim]
    return {"killed": victim, "sessions_moved": len(moved), "rate_hz": rate,
            "answered_again_s": {"median": float(np.median(again)), "max": float(max(again))}}


def run_count(n: int, tmp: Path, endpoint: str, redis_port: int, a) -> dict:
    servers = {}
    plant = None
    try:
        for i in range(1, n + 1):
            rid = f"r{i}"
            servers[rid] = start_service(
                tmp, EVAP_REPLICA_ID=rid, EVAP_ZENOH_MODE="client", EVAP_ZENOH_CONNECT=endpoint,
                EVAP_ZENOH_LISTEN="", EVAP_STATE=f"redis://127.0.0.1:{redis_port}/{n}",
                EVAP_SNAPSHOT_S="1", EVAP_MODEL="/nonexistent.pt", EVAP_DEFAULT_BACKEND="ekf",
                EVAP_MAX_SESSIONS="1024")
        wait_for(lambda: settled(servers, set(servers)), 60, "the replicas' views to agree")
        sids = [f"bench-{n}-{i}" for i in range(a.sessions)]
        plant = ZenohPlant(endpoint, sids)
        time.sleep(1.0)  # the router propagates the subscriber
        print(f"{n} replica(s): Zenoh ...", file=sys.stderr)
        out = {"replicas": n, "zenoh": bench_zenoh(plant, sids, a.zenoh_samples, a.window,
                                                   a.seed)}
        wait_for(lambda: settled(servers, set(servers)), 60, "the views")
        print(f"{n} replica(s): HTTP ...", file=sys.stderr)
        urls = [servers[r].url for r in sorted(servers)]
        out["http"] = asyncio.run(_http_load(urls, sids[:a.clients], a.seconds, a.seed + 1))
        if n >= 2:
            print(f"{n} replica(s): forwarding, failover ...", file=sys.stderr)
            out["forwarding"] = bench_forwarding(servers, sids, a.forward_requests, a.seed + 2)
            out["failover"] = bench_failover(plant, servers, sids, a.rate, a.seed + 3)
        return out
    finally:
        if plant is not None:
            plant.close()
        for srv in servers.values():
            srv.stop()


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m benchmarks.cluster", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--replicas", default="1,2,3", help="replica counts, one run each")
    p.add_argument("--sessions", type=int, default=96)
    p.add_argument("--zenoh-samples", type=int, default=100, help="per session, Zenoh leg")
    p.add_argument("--window", type=int, default=256, help="Zenoh samples in flight at most")
    p.add_argument("--clients", type=int, default=32, help="HTTP closed-loop clients")
    p.add_argument("--seconds", type=float, default=10.0, help="HTTP leg's duration")
    p.add_argument("--forward-requests", type=int, default=200)
    p.add_argument("--rate", type=float, default=10.0, help="failover leg: rounds per second")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="also write the JSON here")
    a = p.parse_args(argv)
    if not Path(REDIS).exists():
        p.error(f"needs redis-server ({REDIS}): apt-get install redis-server")
    tmp = Path(tempfile.mkdtemp(prefix="bench-cluster-"))
    report = {"benchmark": "cluster", "machine": {
        "cpus": os.cpu_count(), "platform": platform.platform(),
        "python": platform.python_version(), "loadavg_before": os.getloadavg()},
        "settings": {k: v for k, v in vars(a).items() if k != "json"}, "runs": []}
    redis_proc, redis_port = start_redis(tmp)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(tmp, endpoint)
    try:
        for n in [int(x) for x in a.replicas.split(",") if x.strip()]:
            report["runs"].append(run_count(n, tmp, endpoint, redis_port, a))
    finally:
        router.terminate()
        router.wait(10)
        redis_proc.terminate()
        redis_proc.wait(10)
    report["machine"]["loadavg_after"] = os.getloadavg()
    emit(report, a.json)
    return report


if __name__ == "__main__":
    main()
