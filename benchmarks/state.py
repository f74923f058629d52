"""What sessions that outlive the process cost: snapshot rounds, HTTP latency during them,
restore and time to ready. Prints one JSON object.

    python -m benchmarks.state                         # 1000 meta_filter sessions, shipped model
    python -m benchmarks.state --sessions 100 --duration 3   # a quick check

1. A state file of ``--sessions`` meta_filter sessions with full windows (``--samples`` each,
   past the window's first rebuild) is written with the service's own store and records.
2. A service starts on it (``EVAP_SNAPSHOT_S`` = ``--snapshot-s``): the time from the process
   start to ``/readyz`` ready, and from ``/healthz`` up to ready (the restore), are measured.
3. An HTTP load (``--clients`` closed-loop clients posting one sample at a time, round robin
   over every session, so every snapshot round writes all of them) runs ``--duration`` s with
   the snapshots, then as long with them off (``EVAP_SNAPSHOT_S`` = a day, same sessions):
   latency percentiles side by side, and the service's own snapshot figures
   (``evap_snapshot_seconds``: one round, copy and write; ``evap_snapshot_copy_seconds``: the
   event loop's share).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import platform
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from benchmarks.harness import start_service, wait_for
from filters.meta import DEFAULT_MODEL, MetaFilterEngine
from service.core.record import SessionRecord
from service.state.sqlite import SQLiteStore


def write_state(path: Path, model: Path, n: int, samples: int, seed: int) -> float:
    """A state file of n meta_filter sessions, each ``samples`` long; returns its size [MB]."""
    rng = np.random.default_rng(seed)
    engine = MetaFilterEngine(model, max_streams=64)
    u_s, y_s = np.array([191.713, 215.888]), 50.5
    store = SQLiteStore(path)
    store.open()
    now = time.time()
    for c in range(0, n, 64):
        b = min(64, n - c)
        w = np.concatenate([u_s + rng.normal(0, 5, (b, samples, 2)),
                            y_s + rng.normal(0, 1, (b, samples, 1))], axis=2)
        streams = [engine.open() for _ in range(b)]
        ests = engine.restore(streams, w)
        records = []
        for i, (s, e) in enumerate(zip(streams, ests, strict=True)):
            ring = np.zeros((engine.n_ctx, 8))
            ring[:, :3] = w[i, -engine.n_ctx:]
            ring[:, 7] = 1.0
            records.append(SessionRecord(
                session_id=f"bench-{c + i}", backend="meta_filter", k=samples - 1, params=None,
                created_at=now, last_seen_at=now, n_outside_support=0,
                last={"k": e.k, "x_hat": e.x_hat, "x_std": e.x_std, "in_support": True},
                ring=ring, filter=engine.state_of(s), snapshot_at=now,
                model_digest=engine.digest))
            engine.close(s)
        store.write(records, [], clean=True)
    store.close()
    return sum(p.stat().st_size for p in path.parent.glob(path.name + "*")) / 1e6


async def load(url: str, ids: list[str], clients: int, duration: float) -> list[float]:
    lat: list[float] = []
    sample = {"u": [191.7, 215.9], "y": [50.5]}

    async def client(j: int) -> None:
        async with httpx.AsyncClient(base_url=url, timeout=30.0) as c:
            i, end = j, time.monotonic() + duration
            while time.monotonic() < end:
                t0 = time.perf_counter()
                r = await c.post(f"/sessions/{ids[i % len(ids)]}/samples", json=sample)
                lat.append(time.perf_counter() - t0)
                r.raise_for_status()
                i += clients

    await asyncio.gather(*(client(j) for j in range(clients)))
    return lat


def percentiles(lat: list[float]) -> dict:
    a = np.array(lat) * 1e3
    return {"requests": len(a), "p50_ms": round(float(np.percentile(a, 50)), 3),
            "p99_ms": round(float(np.percentile(a, 99)), 3),
            "max_ms": round(float(a.max()), 3)}


def histogram(text: str, name: str) -> dict:
    vals = {}
    for line in text.splitlines():
        for key in ("sum", "count"):
            if line.startswith(f"{name}_{key} "):
                vals[key] = float(line.split()[-1])
    n = vals.get("count", 0.0)
    return {"rounds": int(n), "mean_s": round(vals["sum"] / n, 4) if n else None}


def run_service(state: Path, model: Path, snapshot_s: float, ids, args, log_dir: Path) -> dict:
    t0 = time.monotonic()
    srv = start_service(log_dir, EVAP_ZENOH="off", EVAP_MODEL=str(model),
                        EVAP_STATE=f"sqlite:///{state}", EVAP_SNAPSHOT_S=str(snapshot_s),
                        EVAP_MAX_SESSIONS=str(max(1024, len(ids))))
    t_up = time.monotonic()
    try:
        ready = wait_for(lambda: httpx.get(srv.url + "/readyz").status_code == 200 and
                         httpx.get(srv.url + "/readyz").json(), 600, "/readyz")
        t_ready = time.monotonic()
        lat = asyncio.run(load(srv.url, ids, args.clients, args.duration))
        metrics = httpx.get(srv.url + "/metrics").text
    finally:
        srv.stop()
    return {"start_to_ready_s": round(t_ready - t0, 3),
            "restore_s": round(t_ready - t_up, 3),
            "restored": ready["state"]["restored"], "latency": percentiles(lat),
            "snapshot_round": histogram(metrics, "evap_snapshot_seconds"),
            "snapshot_loop_share": histogram(metrics, "evap_snapshot_copy_seconds"),
            "snapshot_failures": sum(float(line.split()[-1]) for line in metrics.splitlines()
                                     if line.startswith("evap_snapshot_failures_total "))}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    p.add_argument("--sessions", type=int, default=1000)
    p.add_argument("--samples", type=int, default=700, help="per session (window full)")
    p.add_argument("--snapshot-s", type=float, default=1.0)
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--duration", type=float, default=15.0, help="seconds of load, per run")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        state = d / "state.sqlite"
        t0 = time.perf_counter()
        size = write_state(state, args.model, args.sessions, args.samples, args.seed)
        build = time.perf_counter() - t0
        ids = [f"bench-{i}" for i in range(args.sessions)]
        base = state.with_name("base.sqlite")
        base.write_bytes(state.read_bytes())  # the same sessions for both runs
        with_snap = run_service(state, args.model, args.snapshot_s, ids, args, d)
        without = run_service(base, args.model, 86400.0, ids, args, d)
    ratio = with_snap["latency"]["p99_ms"] / without["latency"]["p99_ms"]
    print(json.dumps({
        "machine": platform.processor() or platform.machine(), "model": str(args.model),
        "sessions": args.sessions, "samples_per_session": args.samples,
        "state_file_mb": round(size, 1), "state_file_build_s": round(build, 1),
        "snapshots": {"every_s": args.snapshot_s, **with_snap},
        "no_snapshots": without,
        "p99_ratio_with_over_without": round(ratio, 3), "p99_goal": 1.2,
    }, indent=1))


if __name__ == "__main__":
    main()
