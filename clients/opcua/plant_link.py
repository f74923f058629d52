"""One OPC UA server of plants: the connection, its one subscription, the nodes' readings, writes.

:meth:`ServerLink.run` connects (security from the map: :mod:`clients.opcua.security`), checks
that every mapped node exists, reads the data type of each node it will write, and subscribes
to data changes of every node it reads: ONE subscription for all the plants on this server,
with the ``StatusValueTimestamp`` trigger, so a value the plant refreshes with a new source
timestamp counts as fresh even when it did not change. Each notification becomes a
:class:`~clients.opcua.sampling.Reading` in the node's history.

When the connection is lost (the server stopped, the network broke, the watchdog's probe
failed) every node is marked disconnected (ticks are gaps, counted), and the link reconnects
with exponential backoff from ``reconnect_min_s`` to ``reconnect_max_s``; a new subscription
refreshes every value. A refusal the operator must act on (an untrusted certificate, a wrong
password) is logged once with what to change, and retried at the slowest rate.

Imports asyncua and the bridge's sampling, map and security modules.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from dataclasses import dataclass
from datetime import UTC, datetime

from asyncua import Client, ua

from clients.opcua import security
from clients.opcua.mapfile import BridgeConfig
from clients.opcua.sampling import DISCONNECTED, NodeHistory, Reading

log = logging.getLogger("evap.opcua.plant")

MAX_JOBS = 500  # plants' writes in one Write request at most
# The client probes the server this often, and gives up on it when a probe takes this long. A
# server that stops closes its connections (noticed at once); the probe is for a network that
# breaks silently. 1 s (asyncua's default) took a busy server for a dead one.
WATCHDOG_S = 5.0

_INTEGER = {ua.VariantType.SByte, ua.VariantType.Byte, ua.VariantType.Int16,
            ua.VariantType.UInt16, ua.VariantType.Int32, ua.VariantType.UInt32,
            ua.VariantType.Int64, ua.VariantType.UInt64}


@dataclass
class LinkCounters:
    connects: int = 0
    disconnects: int = 0
    notifications: int = 0
    writes: int = 0  # Write requests that succeeded (each with the writes of many plants)
    write_errors: int = 0  # node writes the server refused


class _Handler:
    """The subscription's callbacks: readings into the histories (never blocks)."""

    def __init__(self, link: ServerLink, generation: int, handles: dict[int, str]):
        self.link, self.generation, self.handles = link, generation, handles

    def datachange_notification(self, node, val, data) -> None:
        if self.generation != self.link.generation:
            return  # a late notification of a connection already given up
        item = data.monitored_item
        key = self.handles.get(item.ClientHandle)
        if key is not None:
            self.link.record(key, item.Value)

    def status_change_notification(self, status) -> None:
        if self.generation == self.link.generation:
            code = getattr(status, "Status", status)
            log.warning("%s: subscription status %s", self.link.url, code)
            if not ua.StatusCode(getattr(code, "value", 0)).is_good():
                self.link.lost("subscription status " + str(code))


class ServerLink:
    def __init__(self, url: str, cfg: BridgeConfig, read_nodes: list[str],
                 write_nodes: list[str]):
        self.url, self.cfg = url, cfg
        self.read_nodes = list(dict.fromkeys(read_nodes))
        self.write_nodes = list(dict.fromkeys(write_nodes))
        self.histories = {n: NodeHistory() for n in self.read_nodes}
        self.write_types: dict[str, ua.VariantType] = {}
        self.missing: dict[str, str] = {}  # node -> why it cannot be used
        self.counters = LinkCounters()
        self.client: Client | None = None
        self.connected = False
        self.up = asyncio.Event()  # set while connected
        self.generation = 0
        self.last_error = ""
        self.stamp_writes = True  # False once the server refused a written source timestamp
        self._jobs: list[tuple[list, float | None, asyncio.Future]] = []
        self._jobs_wake = asyncio.Event()
        self._lost = asyncio.Event()

    # --- readings ---------------------------------------------------------------------------

    def record(self, key: str, dv: ua.DataValue) -> None:
        status = dv.StatusCode if dv.StatusCode is not None else ua.StatusCode()
        ts = dv.SourceTimestamp or dv.ServerTimestamp
        value = dv.Value.Value if dv.Value is not None else None
        self.histories[key].add(Reading(time.monotonic(), value, status.is_good(), status.name,
                                        ts.timestamp() if ts else time.time()))
        self.counters.notifications += 1

    def _mark_disconnected(self) -> None:
        now, wall = time.monotonic(), time.time()
        for h in self.histories.values():
            h.add(Reading(now, None, False, DISCONNECTED, wall))

    def lost(self, why: str) -> None:
        if self.connected:
            log.warning("%s: connection lost (%s); reconnecting", self.url, why)
        self._lost.set()

    # --- the connection ---------------------------------------------------------------------

    async def run(self) -> None:
        """Stay connected for ever (cancel to stop); never raises."""
        delay = self.cfg.reconnect_min_s
        while True:
            self.generation += 1
            self._lost.clear()
            client = Client(self.url, timeout=self.cfg.request_timeout_s,
                            watchdog_intervall=WATCHDOG_S)
            slow = False
            try:
                await security.apply(client, self.url, self.cfg.security, self.cfg.path)

                async def on_lost(exc: Exception) -> None:
                    self.lost(type(exc).__name__)

                client.connection_lost_callback = on_lost
                await client.connect()
                self.client = client
                await self._check_nodes(client)
                await self._subscribe(client)
                self.connected = True
                self.up.set()
                self.counters.connects += 1
                if self.last_error:
                    log.info("%s: connected", self.url)
                self.last_error = ""
                delay = self.cfg.reconnect_min_s
                await self._lost.wait()
            except asyncio.CancelledError:
                await self._close(client)
                raise
            except Exception as exc:
                why = security.explain(exc, self.url, self.cfg.security)
                slow = why is not None
                why = why or f"{self.url}: cannot connect: {type(exc).__name__}: {exc}"[:400]
                if why != self.last_error:
                    (log.error if slow else log.warning)("%s", why)
                self.last_error = why
            if self.connected:
                self.counters.disconnects += 1
            self.connected = False
            self.up.clear()
            self.generation += 1  # notifications of this client are ignored from now on
            self._mark_disconnected()
            await self._close(client)
            await asyncio.sleep(self.cfg.reconnect_max_s if slow else delay)
            delay = min(2 * delay, self.cfg.reconnect_max_s)

    async def _close(self, client: Client) -> None:
        self.client = None
        with contextlib.suppress(Exception):  # a dead connection has nothing to close
            await asyncio.wait_for(client.disconnect(), timeout=2.0)

    async def _check_nodes(self, client: Client) -> None:
        """Every node must exist; the written ones' data types say how to write them."""
        self.missing.clear()
        ids = [ua.NodeId.from_string(n) for n in self.read_nodes + self.write_nodes]
        dvs = await client.uaclient.read_attributes(ids, ua.AttributeIds.DataType)
        for name, dv in zip(self.read_nodes + self.write_nodes, dvs, strict=True):
            if dv.StatusCode is not None and not dv.StatusCode.is_good():
                self.missing[name] = dv.StatusCode.name
            elif name in self.write_nodes:
                t = dv.Value.Value
                builtin = t.NamespaceIndex == 0 and isinstance(t.Identifier, int) and \
                    1 <= t.Identifier <= 25
                self.write_types[name] = ua.VariantType(t.Identifier) if builtin else \
                    ua.VariantType.Double
        for name, why in self.missing.items():
            log.error("%s: node %s cannot be used (%s): check the map file", self.url, name, why)

    async def _subscribe(self, client: Client) -> None:
        handles = {i: n for i, n in enumerate(self.read_nodes, 1) if n not in self.missing}
        params = ua.CreateSubscriptionParameters(
            RequestedPublishingInterval=self.cfg.publish_ms,
            RequestedLifetimeCount=max(30, math.ceil(30_000 / self.cfg.publish_ms)),
            RequestedMaxKeepAliveCount=max(3, math.ceil(2_000 / self.cfg.publish_ms)),
            MaxNotificationsPerPublish=0, PublishingEnabled=True, Priority=0)
        sub = await client.create_subscription(params, _Handler(self, self.generation, handles))
        requests = []
        for handle, name in handles.items():
            mp = ua.MonitoringParameters(
                ClientHandle=handle, SamplingInterval=0.0, QueueSize=1, DiscardOldest=True,
                Filter=ua.DataChangeFilter(Trigger=ua.DataChangeTrigger.StatusValueTimestamp))
            requests.append(ua.MonitoredItemCreateRequest(
                ItemToMonitor=ua.ReadValueId(NodeId=ua.NodeId.from_string(name),
                                             AttributeId=ua.AttributeIds.Value),
                MonitoringMode=ua.MonitoringMode.Reporting, RequestedParameters=mp))
        results = await sub.create_monitored_items(requests)
        for (_, name), res in zip(handles.items(), results, strict=True):
            if isinstance(res, ua.StatusCode):
                self.missing[name] = res.name
                log.error("%s: cannot monitor %s (%s)", self.url, name, res.name)

    # --- writes -----------------------------------------------------------------------------

    async def write(self, items: list[tuple[str, object]],
                    source_time: float | None) -> bool | None:
        """Write ``(node, value)`` pairs stamped with ``source_time`` (Unix [s]; None: no
        source timestamp), in one Write request with what the other plants write at the same
        moment (:meth:`write_loop`). True: written; False: the server refused a node (counted;
        that node is not written again); None: not connected, write it later."""
        if self.client is None or not self.connected:
            return None
        fut = asyncio.get_running_loop().create_future()
        self._jobs.append((items, source_time, fut))
        self._jobs_wake.set()
        return await fut

    async def write_loop(self) -> None:
        """Send the queued writes: all of those waiting in one request, while the previous
        one is on its way (cancel to stop). One job per plant at a time, so a plant's writes
        reach the server in order."""
        while True:
            if not self._jobs:
                self._jobs_wake.clear()
                await self._jobs_wake.wait()
                continue
            jobs, self._jobs = self._jobs[:MAX_JOBS], self._jobs[MAX_JOBS:]
            try:
                results = await self._write_jobs(jobs)
            except asyncio.CancelledError:
                for *_, fut in jobs:
                    fut.cancel()
                raise
            except Exception:
                log.exception("%s: writing failed", self.url)
                results = [None] * len(jobs)
            for (*_, fut), r in zip(jobs, results, strict=True):
                if not fut.done():
                    fut.set_result(r)

    async def _write_jobs(self, jobs: list) -> list[bool | None]:
        client = self.client
        if client is None or not self.connected:
            return [None] * len(jobs)
        ids, dvs, owner = [], [], []
        for j, (items, source_time, _) in enumerate(jobs):
            ts = None
            if source_time is not None and self.stamp_writes:
                ts = datetime.fromtimestamp(source_time, UTC)
            for name, value in items:
                if name in self.missing:
                    continue
                vt = self.write_types.get(name, ua.VariantType.Double)
                ids.append(ua.NodeId.from_string(name))
                dvs.append(ua.DataValue(ua.Variant(_convert(value, vt), vt), SourceTimestamp=ts))
                owner.append((j, name))
        out: list[bool | None] = [True] * len(jobs)
        if not ids:
            return out
        try:
            results = await client.uaclient.write_attributes(ids, dvs, ua.AttributeIds.Value)
        except Exception as exc:  # the connection broke: the run loop sees it too
            log.debug("%s: write failed: %r", self.url, exc)
            if isinstance(exc, ua.UaStatusCodeError) and self.connected:
                self.counters.write_errors += len(ids)
                return [False] * len(jobs)  # a refusal of the whole request
            return [None] * len(jobs)
        bad = [(j, name, r.name) for (j, name), r in zip(owner, results, strict=True)
               if not r.is_good()]
        if self.stamp_writes and any(why == "BadWriteNotSupported" for *_, why in bad):
            log.warning("%s: the server does not take source timestamps on writes: estimates "
                        "are written without them", self.url)
            self.stamp_writes = False
            return await self._write_jobs(jobs)
        for j, name, why in bad:
            out[j] = False
            self.counters.write_errors += 1
            if name not in self.missing:
                self.missing[name] = why
                log.error("%s: writing %s refused (%s): not written from now on; check the "
                          "node's type and access level", self.url, name, why)
        self.counters.writes += 1
        return out


def _convert(value: object, vt: ua.VariantType) -> object:
    if vt == ua.VariantType.Boolean:
        return bool(value)
    if vt == ua.VariantType.String:
        return str(value)
    if vt in _INTEGER:
        return int(value)
    return float(value)
