"""``python -m clients.opcua_bridge MAP.toml``: plants on OPC UA, estimates from the service.

The bridge runs beside the service. For every OPC UA server in the map it holds one connection
and one subscription (:mod:`clients.opcua.plant_link`); for every plant, one session at the
service (:mod:`clients.opcua.service_link` over REST, :mod:`clients.opcua.zenoh_link` when the
map's ``service`` is a Zenoh endpoint). Its own clock ticks every ``period_s``, aligned to
whole multiples of the period in Unix time; at each tick every plant's latest Good, fresh
values become one sample (:mod:`clients.opcua.sampling`), or a counted gap. A tick the process
missed (it was stalled) is taken late, in order, with the values known at its time, and never
twice. Each plant's session is of the plant's class (the map's ``plant``): its samples have the
class's inputs and outputs, its estimates one value per state. Each answer is written to the
plant's mapped nodes with the sample's source timestamp: ``x_hat``, ``x_std`` (one standard
deviation, as the service answers it, the class's units), ``x_band95`` where mapped (95 %
half-widths, 1.96 standard deviations), ``in_support``, ``k``, and the plant's counters as
JSON on ``status`` and ``gaps``.

The process never stops for a plant or a service that goes away: it reconnects (backoff) and
buffers (bounded, counted). It stops on SIGINT or SIGTERM, after sending what it can within
``--drain-s``.

Imports the bridge's modules, asyncua, httpx and zenoh; nothing of the service.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import signal
import stat
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import httpx
import numpy as np

from clients.opcua import sampling
from clients.opcua.mapfile import BridgeConfig, MapError, PlantMap, load
from clients.opcua.plant_link import ServerLink
from clients.opcua.service_link import Answer, Pending, PlantSession, ServiceHealth
from clients.opcua.zenoh_link import ZenohPlantSession, ZenohService

log = logging.getLogger("evap.opcua")

HALF_WIDTH_95 = 1.959963984540054  # the normal distribution's 97.5 % quantile (x_band95)
LATENCY_KEEP = 200_000  # (tick time, tick-to-written latency) pairs kept for the statistics
PLANTS_PER_POOL = 8  # plants sharing one HTTP connection pool


@dataclass
class PlantCounters:
    ticks: int = 0
    samples: int = 0
    late: int = 0  # ticks taken more than half a period after their time
    written: int = 0  # estimates written to the plant's nodes
    writes_dropped: int = 0  # estimates not written: the server was away for too long
    gaps: Counter = field(default_factory=Counter)  # reason -> ticks


class PlantRunner:
    """One plant: its ticks, its session, the writes of its estimates (in order)."""

    def __init__(self, plant: PlantMap, link: ServerLink, cfg: BridgeConfig,
                 service: httpx.AsyncClient | ZenohService, latencies: deque,
                 health: ServiceHealth):
        self.plant, self.link, self.cfg = plant, link, cfg
        self.counters = PlantCounters()
        self.session = (ZenohPlantSession(plant, cfg, service, self.on_answers, health)
                        if isinstance(service, ZenohService) else
                        PlantSession(plant, cfg, service, self.on_answers, health))
        self.latencies = latencies
        self.last_gap: sampling.Gap | None = None
        self._writes: deque[tuple[list, float | None, float | None]] = deque()
        self._wake = asyncio.Event()
        self._said_length = False

    def tick(self, n: int, t_mono: float, t_wall: float, late: bool) -> None:
        c = self.counters
        c.ticks += 1
        c.late += late
        got = sampling.take(self.plant, self.link.histories, t_mono, t_wall)
        if isinstance(got, sampling.Gap):
            if got.reason == "no_value" and got.node in self.link.missing:
                got = sampling.Gap("bad_node", got.node, self.link.missing[got.node])
            c.gaps[got.reason] += 1
            if self.last_gap is None or self.last_gap.reason != got.reason:
                log.info("plant %s: gap from tick %d on (%s)", self.plant.session, n,
                         got.describe())
            self.last_gap = got
            self._queue(self._status_items("gap"), None, None)
            return
        if self.last_gap is not None:
            log.info("plant %s: sampling again at tick %d", self.plant.session, n)
        self.last_gap = None
        c.samples += 1
        self.session.enqueue(Pending(n, t_mono, got, t_wall))

    async def on_answers(self, answers: list[Answer]) -> None:
        for a in answers:
            if len(a.x_hat) != len(self.plant.x_hat):
                self._wrong_length(a)
                continue
            items: list[tuple[str, object]] = list(zip(self.plant.x_hat, a.x_hat, strict=True))
            if a.x_std and len(a.x_std) == len(a.x_hat):  # one standard deviation each
                if self.plant.x_std:
                    items += list(zip(self.plant.x_std, a.x_std, strict=True))
                if self.plant.x_band95:
                    items += [(n, HALF_WIDTH_95 * s)
                              for n, s in zip(self.plant.x_band95, a.x_std, strict=True)]
            if self.plant.in_support and a.in_support is not None:
                items.append((self.plant.in_support, bool(a.in_support)))
            if self.plant.k:
                items.append((self.plant.k, a.k))
            self._queue(items + self._status_items("ok"), a.pending.sample.source_time,
                        a.pending.t_tick)

    def _wrong_length(self, a: Answer) -> None:
        """An estimate of another class's length (a session of another class): not written."""
        if not self._said_length:
            self._said_length = True
            cls = self.plant.plant_class
            log.error("plant %s: the service answered %d state(s), the map's plant class %s "
                      "has %d (%s): the session at the service is of another class; delete "
                      "it there (it is created again with the map's class), or map another "
                      "session", self.plant.session, len(a.x_hat), cls.name, cls.nx,
                      ", ".join(cls.state_names))

    def _status_items(self, state: str) -> list[tuple[str, object]]:
        items: list[tuple[str, object]] = []
        if self.plant.status:
            items.append((self.plant.status, json.dumps(self.status(state), sort_keys=True)))
        if self.plant.gaps:
            items.append((self.plant.gaps, sum(self.counters.gaps.values())))
        return items

    def status(self, state: str | None = None) -> dict:
        c, s = self.counters, self.session
        if state is None:
            state = "gap" if self.last_gap else "ok"
        if not self.link.connected:
            state = "plant_disconnected"
        elif not s.reachable and s.last_error:
            state = "service_unreachable"
        return {"state": state, "ticks": c.ticks, "samples": c.samples,
                "gaps": sum(c.gaps.values()), "gap_reasons": dict(c.gaps), "late": c.late,
                "answered": s.counters.answered, "written": c.written,
                "writes_dropped": c.writes_dropped,
                "unanswered": s.counters.unanswered, "dropped": s.counters.dropped,
                "refused": s.counters.refused, "buffered": s.buffered,
                "session_recreated": s.counters.recreated,
                "last_gap": self.last_gap.describe() if self.last_gap else None}

    def _queue(self, items: list, source_time: float | None, t_tick: float | None) -> None:
        if not items:
            return
        if t_tick is None and self._writes and self._writes[-1][2] is None:
            self._writes.pop()  # a status not written yet is superseded by this one
        if len(self._writes) >= self.cfg.buffer:  # the plant's server is away for long
            self._writes.popleft()
            self.counters.writes_dropped += 1
        self._writes.append((items, source_time, t_tick))
        self._wake.set()

    def idle(self) -> bool:
        return not self._writes and not self.session.buffered

    async def write_loop(self) -> None:
        """Write the queued estimates and statuses in order (cancel to stop)."""
        while True:
            if not self._writes:
                self._wake.clear()
                await self._wake.wait()
                continue
            if not self.link.connected:  # keep them, in order, until the server is back
                await self.link.up.wait()
                continue
            job = self._writes.popleft()
            items, source_time, t_tick = job
            try:
                ok = await self.link.write(items, source_time)
            except Exception:  # never let one write stop the plant's writes
                log.exception("plant %s: write failed", self.plant.session)
                ok = False
            if ok is None:  # not connected after all: written when it is back
                self._writes.appendleft(job)
                await asyncio.sleep(0.05)  # the link's own loop notices the loss meanwhile
                continue
            if ok and t_tick is not None:
                self.counters.written += 1
                self.latencies.append((t_tick, time.monotonic() - t_tick))


class Bridge:
    def __init__(self, cfg: BridgeConfig):
        self.cfg = cfg
        self.links = {url: ServerLink(
            url, cfg, [n.node for p in cfg.plants if p.server == url for n in p.read_nodes()],
            [n for p in cfg.plants if p.server == url for n in p.write_nodes()])
            for url in cfg.servers()}
        self.latencies: deque[tuple[float, float]] = deque(maxlen=LATENCY_KEEP)
        self.runners: list[PlantRunner] = []
        self.ticks = 0
        self.started = asyncio.Event()  # set at the first tick

    async def run(self, stop: asyncio.Event, drain_s: float = 5.0,
                  report_s: float = 60.0) -> None:
        # One HTTP connection per plant (its requests are sequential), in pools of a few:
        # httpcore's pool assigns requests in time quadratic in its connections, which at
        # 100 connections in one pool cost more than the requests themselves.
        n_pools = math.ceil(len(self.cfg.plants) / PLANTS_PER_POOL)
        limits = httpx.Limits(max_connections=PLANTS_PER_POOL + 1,
                              max_keepalive_connections=PLANTS_PER_POOL + 1)
        async with contextlib.AsyncExitStack() as stack:
            health = ServiceHealth()
            tasks = []
            if self.cfg.over_zenoh:  # one Zenoh session for all plants
                zenoh_service = ZenohService(self.cfg)
                stack.callback(zenoh_service.close)
                tasks.append(asyncio.create_task(zenoh_service.connect(), name="zenoh"))
                pools = [zenoh_service] * n_pools
            else:
                pools = [await stack.enter_async_context(httpx.AsyncClient(
                    timeout=self.cfg.request_timeout_s, limits=limits))
                    for _ in range(n_pools)]
            self.runners = [PlantRunner(p, self.links[p.server], self.cfg,
                                        pools[i // PLANTS_PER_POOL], self.latencies, health)
                            for i, p in enumerate(self.cfg.plants)]
            if self.cfg.over_zenoh:
                stack.callback(lambda: [r.session.close() for r in self.runners])
            tasks += [asyncio.create_task(link.run(), name=f"link {url}")
                      for url, link in self.links.items()]
            tasks += [asyncio.create_task(link.write_loop(), name=f"writes {url}")
                      for url, link in self.links.items()]
            for r in self.runners:
                tasks.append(asyncio.create_task(r.session.run(), name=f"send {r.plant.session}"))
                tasks.append(asyncio.create_task(r.write_loop(), name=f"write {r.plant.session}"))
            ticker = asyncio.create_task(self._ticks(), name="ticks")
            reporter = asyncio.create_task(self._report(report_s), name="report")
            try:
                await stop.wait()
            finally:
                ticker.cancel()
                reporter.cancel()
                deadline = time.monotonic() + drain_s
                while time.monotonic() < deadline and not all(r.idle() for r in self.runners):
                    await asyncio.sleep(0.05)
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, ticker, reporter, return_exceptions=True)
        log.info("stopped: %s", json.dumps(self.stats()))

    async def _ticks(self) -> None:
        period = self.cfg.period_s
        wall0 = (math.floor(time.time() / period) + 1) * period  # the next whole multiple
        mono0 = time.monotonic() + (wall0 - time.time())
        n = 0
        while True:
            t = mono0 + n * period
            await asyncio.sleep(max(0.0, t - time.monotonic()))
            now = time.monotonic()
            due = int((now - mono0) // period) + 1 - n  # ticks whose time has come
            skip = max(0, due - (self.cfg.buffer + 1))  # beyond what any buffer holds
            if skip:
                log.warning("the bridge was stalled for %.0f s: %d tick(s) dropped, the "
                            "rest sent late", now - t, skip)
                for r in self.runners:
                    r.session.counters.dropped += skip
                n += skip
            while (t := mono0 + n * period) <= now:
                late = now - t > period / 2
                for r in self.runners:
                    r.tick(n, t, wall0 + n * period, late)
                n += 1
                self.ticks += 1
            self.started.set()

    async def _report(self, every: float) -> None:
        while True:
            await asyncio.sleep(every)
            log.info("%s", json.dumps(self.stats()))

    def stats(self) -> dict:
        """Counters of all plants and the tick-to-written latency [s]."""
        total: Counter = Counter()
        gaps: Counter = Counter()
        for r in self.runners:
            s = r.status()
            gaps.update(s.pop("gap_reasons"))
            total.update({k: v for k, v in s.items() if isinstance(v, int)})
        lat = np.array([d for _, d in self.latencies]) if self.latencies else np.zeros(0)
        period = self.cfg.period_s
        return {
            "plants": len(self.runners), "ticks_per_plant": self.ticks, **dict(total),
            "gap_reasons": dict(gaps),
            "write_errors": sum(link.counters.write_errors for link in self.links.values()),
            "reconnects": sum(max(0, link.counters.connects - 1)
                              for link in self.links.values()),
            "latency_s": {"n": int(lat.size),
                          **({"p50": float(np.percentile(lat, 50)),
                              "p99": float(np.percentile(lat, 99)), "max": float(lat.max()),
                              "within_period": float(np.mean(lat <= period))}
                             if lat.size else {})},
        }


def _warn_inline_secrets(path) -> None:
    """A map file holding a secret in clear should be readable by its owner alone."""
    try:
        text = path.read_text()
        mode = path.stat().st_mode
    except OSError:
        return
    inline = any(line.strip().startswith(("api_key =", "api_key=", "password =", "password="))
                 for line in text.splitlines())
    if inline and mode & (stat.S_IRGRP | stat.S_IROTH):
        log.warning("%s holds a secret and is readable by others: chmod 600 it, or use "
                    "api_key_env / password_env", path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m clients.opcua_bridge",
        description="Bridge plants on OPC UA to the estimation service: sample the mapped nodes "
                    "every period_s, send each plant's sample to its session (over REST, or "
                    "over Zenoh when the map's service is a Zenoh endpoint such as "
                    "tcp/127.0.0.1:7447), write the estimates back to the plant's nodes. The "
                    "map file's format: docs/opcua.md (SPEC 10).")
    p.add_argument("map", help="the map file (TOML)")
    p.add_argument("--check", action="store_true",
                   help="check the map file, print what it maps, and exit")
    p.add_argument("--drain-s", type=float, default=5.0,
                   help="on SIGINT/SIGTERM, send buffered ticks for at most this long [s]")
    p.add_argument("--report-s", type=float, default=60.0,
                   help="log the counters and latency this often [s]")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    a = p.parse_args(argv)
    logging.basicConfig(level=a.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if a.log_level != "DEBUG":  # asyncua's own warnings repeat what the bridge says
        logging.getLogger("asyncua").setLevel(logging.CRITICAL)
        logging.getLogger("httpx").setLevel(logging.WARNING)  # a line per request otherwise
    try:
        cfg = load(a.map)
    except MapError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    _warn_inline_secrets(cfg.path)
    if a.check:
        print(json.dumps({"servers": cfg.servers(), "period_s": cfg.period_s,
                          "service": cfg.service, "security": cfg.security.policy,
                          "plants": [{"session": p.session, "plant": p.plant}
                                     for p in cfg.plants]}, indent=2))
        return 0
    log.info("bridging %d plant(s) on %s to %s every %g s", len(cfg.plants),
             ", ".join(cfg.servers()), cfg.service, cfg.period_s)
    asyncio.run(_serve(cfg, a.drain_s, a.report_s))
    return 0


async def _serve(cfg: BridgeConfig, drain_s: float, report_s: float) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await Bridge(cfg).run(stop, drain_s, report_s)


if __name__ == "__main__":
    sys.exit(main())
