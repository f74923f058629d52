"""OPC UA bridge benchmark: many simulated plants on one bridge, tick-to-written latency (JSON).

    python -m benchmarks.opcua --plants 100 --period 1 --seconds 120 --json opcua.json

Starts, on 127.0.0.1: the service (``uvicorn service.app:app``, ``--backend`` meta_filter with
the shipped model, or ekf), one OPC UA server of ``--plants`` simulated plants in real time
(``python -m clients.opcua_plant``, a sample every ``--period`` s, inputs cycled over the kinds
of SPEC 1.4), and runs the bridge (:class:`clients.opcua.bridge.Bridge`, the code behind
``python -m clients.opcua_bridge``) in this process on the map file the plant server wrote,
at ``period_s = --period``. After ``--warmup`` seconds it measures for ``--seconds``:

- ``latency_s``: tick-to-written latency (the tick's time to the write of its estimate to the
  plant's nodes acknowledged by the OPC UA server): p50, p99, max;
- ``answered_within_period``: the fraction of the window's ticks (every plant, every tick)
  whose estimate was written within ``period_s`` of the tick; 1.0 is the goal;
- the counters (ticks, samples, gaps, answered, written, dropped) over the window and the
  bridge process's CPU use.

Each of the three runs in its own process, so the figures include the OPC UA and HTTP hops
(``--via zenoh``: the Zenoh hop instead of HTTP, the map's service the service's Zenoh
endpoint).
On a shared machine the figures say what the machine gave this run; the JSON records the
load average.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import os
import platform
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.harness import ROOT, emit, free_port, start_service, wait_for
from clients.opcua.bridge import Bridge
from clients.opcua.mapfile import load

KINDS = "prbs,slow_prbs,steps,operating,mixture"


def start_plants(n: int, period: float, service: str, backend: str, out: Path) -> tuple:
    port = free_port()
    map_path = out / "map.toml"
    log = out / "plants.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "clients.opcua_plant", "--plants", str(n), "--inputs", KINDS,
         "--port", str(port), "--period", str(period), "--write-map", str(map_path),
         "--service", service, "--backend", backend, "--report-s", "0"],
        cwd=ROOT, stdout=log.open("wb"), stderr=subprocess.STDOUT,
        env={**os.environ, "OMP_NUM_THREADS": "1"})

    def up() -> bool:
        if proc.poll() is not None:
            raise RuntimeError(f"the plant server exited:\n{log.read_text()[-3000:]}")
        return map_path.exists()

    wait_for(up, timeout=120.0, what="the plant server's map file")
    return proc, map_path


def _proc_cpu(pid: int) -> float:
    """CPU seconds (user + system) of process ``pid`` so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def measure(map_path: Path, period: float, warmup: float, seconds: float,
                  others: dict[str, int]) -> dict:
    cfg = dataclasses.replace(load(map_path), period_s=period)
    bridge = Bridge(cfg)
    stop = asyncio.Event()
    task = asyncio.create_task(bridge.run(stop, drain_s=2 * period, report_s=3600))
    await asyncio.sleep(warmup)
    before, ticks0 = bridge.stats(), bridge.ticks
    cpu0, wall0 = _cpu(), time.monotonic()
    other0 = {name: _proc_cpu(pid) for name, pid in others.items()}
    await asyncio.sleep(seconds)
    ticks = bridge.ticks - ticks0
    after = bridge.stats()  # the counters over the window
    wall = time.monotonic() - wall0
    cpu = {"bridge": (_cpu() - cpu0) / wall,
           **{name: (_proc_cpu(pid) - other0[name]) / wall for name, pid in others.items()}}
    # The window's last ticks get their period (and a margin) to be written before the stop:
    # a stop right at the window's end cut off the writes of its last tick, and those counted
    # as late. The latencies are those of the window's ticks, found by their scheduled times.
    await asyncio.sleep(2 * period)
    stop.set()
    await task
    lat = _window_latencies(list(bridge.latencies), wall0, ticks, period)
    delta = {k: after[k] - before[k] for k in ("ticks", "samples", "gaps", "answered",
                                                "written", "dropped", "unanswered")}
    expected = ticks * len(cfg.plants)
    return {
        "window_ticks_per_plant": ticks, "window_ticks": expected, **delta,
        "answered_within_period": float(np.sum(lat <= period)) / expected if expected else 0.0,
        "latency_s": {"n": int(lat.size), "p50": float(np.percentile(lat, 50)),
                      "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}
        if lat.size else {"n": 0},
        "gap_reasons_total": after["gap_reasons"],
        "cpu_cores": cpu,  # CPU seconds per second of the window, per process
    }


def _window_latencies(entries: list[tuple[float, float]], start: float, ticks: int,
                      period: float) -> np.ndarray:
    """The latencies of the ``ticks`` ticks scheduled from the first one at or after
    ``start`` (monotonic), each plant's: the ticks of the measured window, found by their
    scheduled times (multiples of the period from the bridge's start)."""
    if not entries:
        return np.zeros(0)
    t_any = entries[0][0]
    first = t_any + np.ceil((start - t_any) / period - 1e-9) * period
    lo, hi = first - period / 2, first + (ticks - 0.5) * period
    return np.array([d for t, d in entries if lo <= t < hi])


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.opcua", description=__doc__.split(
        "\n\n")[0])
    p.add_argument("--plants", type=int, default=100)
    p.add_argument("--period", type=float, default=1.0, help="period_s of plants and bridge")
    p.add_argument("--seconds", type=float, default=120.0, help="the measured window")
    p.add_argument("--warmup", type=float, default=10.0)
    p.add_argument("--backend", default="meta_filter", choices=["meta_filter", "ekf"])
    p.add_argument("--model", type=Path, default=ROOT / "models" / "meta_filter.pt")
    p.add_argument("--via", default="rest", choices=["rest", "zenoh"],
                   help="the bridge's link to the service: REST (the map's service a URL) or "
                        "Zenoh (the service's Zenoh endpoint)")
    p.add_argument("--json", type=Path, help="also write the JSON here")
    a = p.parse_args()
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    logging.getLogger("asyncua").setLevel(logging.CRITICAL)
    out = Path(tempfile.mkdtemp(prefix="bench-opcua-"))
    machine = {"cpus": os.cpu_count(), "platform": platform.platform(),
               "python": platform.python_version(), "loadavg_before": os.getloadavg()}
    env = {"EVAP_ZENOH": "on" if a.via == "zenoh" else "off", "EVAP_DEFAULT_BACKEND": a.backend,
           "EVAP_MODEL": str(a.model) if a.backend == "meta_filter" else "/nonexistent.pt"}
    svc = start_service(out, **env)
    plants = None
    try:
        service = svc.zenoh_endpoint if a.via == "zenoh" else svc.url
        plants, map_path = start_plants(a.plants, a.period, service, a.backend, out)
        result = asyncio.run(measure(map_path, a.period, a.warmup, a.seconds,
                                     {"plant_server": plants.pid, "service": svc.proc.pid}))
    finally:
        if plants is not None:
            plants.send_signal(signal.SIGINT)
            try:
                plants.wait(30)
            except subprocess.TimeoutExpired:
                plants.kill()
        svc.stop()
    machine["loadavg_after"] = os.getloadavg()
    report = {"benchmark": "opcua", "plants": a.plants, "period_s": a.period,
              "backend": a.backend, "via": a.via, "seconds": a.seconds, "warmup_s": a.warmup,
              "machine": machine, **result,
              "every_tick_answered_within_period": result["answered_within_period"] == 1.0}
    emit(report, a.json)


if __name__ == "__main__":
    main()
