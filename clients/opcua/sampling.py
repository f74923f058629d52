"""What the bridge knew of each node at a tick, and the tick's sample or gap (SPEC 10).

The OPC UA subscription delivers data changes at any time; the estimator wants one sample every
``period_s`` with zero-order-hold inputs. Each node keeps a short :class:`NodeHistory` of the
readings as they were *received* (on the bridge's monotonic clock). A tick at time ``T`` takes,
for every node, the newest reading received at or before ``T``: the latest value on an
on-time tick, and on a tick sent late (the process was stalled) the value it would have sent on
time, not one that arrived during the stall.

A tick is a gap, not a sample, when a node has no value yet, its status is not Good, its source
timestamp is older than ``stale_s`` at the tick, its value is not a finite number, or the plant's
server is disconnected. :func:`take` returns a :class:`Sample` (in the class's units, after each
node's ``scale * value + offset``) or a :class:`Gap` with its reason.

Pure logic: imports no network code (asyncua only for its status-code type, by duck typing).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from clients.opcua.mapfile import InputNode, PlantMap

MAX_HISTORY = 1024  # readings kept per node at most, whatever the tick loop is doing


@dataclass(frozen=True, slots=True)
class Reading:
    received: float  # the bridge's monotonic clock [s]
    value: object
    good: bool
    status: str  # the status code's name ("Good", "BadSensorFailure", "disconnected", ...)
    source_time: float  # the value's source timestamp (Unix [s]): server's or receipt if none


DISCONNECTED = "disconnected"


class NodeHistory:
    """Readings of one node in order of receipt; pruned as ticks go by."""

    def __init__(self) -> None:
        self._readings: deque[Reading] = deque(maxlen=MAX_HISTORY)

    def add(self, r: Reading) -> None:
        self._readings.append(r)

    def as_of(self, t: float) -> Reading | None:
        """The newest reading received at or before ``t``; drops the ones before it (ticks
        come in increasing ``t``, so no later tick needs them)."""
        rs = self._readings
        while len(rs) >= 2 and rs[1].received <= t:
            rs.popleft()
        return rs[0] if rs and rs[0].received <= t else None

    def latest(self) -> Reading | None:
        return self._readings[-1] if self._readings else None


@dataclass(frozen=True, slots=True)
class Sample:
    u: tuple[float, ...]  # one per input of the plant's class
    y: tuple[float, ...]  # one per output
    source_time: float  # Unix [s]: the newest of its values' source timestamps


@dataclass(frozen=True, slots=True)
class Gap:
    reason: str  # no_value, plant_disconnected, bad_quality, stale, not_a_number
    node: str | None = None
    detail: str = ""

    def describe(self) -> str:
        where = f" {self.node}" if self.node else ""
        return f"{self.reason}{where}{': ' + self.detail if self.detail else ''}"


def take(plant: PlantMap, histories: dict[str, NodeHistory], t_mono: float,
         t_wall: float) -> Sample | Gap:
    """The plant's sample at the tick ``t_mono`` (monotonic) = ``t_wall`` (Unix), or a gap."""
    values: list[float] = []
    times: list[float] = []
    gap: Gap | None = None
    for node in plant.read_nodes():
        r = histories[node.node].as_of(t_mono)  # every node, so every history is pruned
        if gap is None:
            gap = _check(node, r, plant.stale_s, t_wall)
            if gap is None:
                values.append(node.scale * float(r.value) + node.offset)
                times.append(r.source_time)
    if gap is not None:
        return gap
    for v, node in zip(values, plant.read_nodes(), strict=True):
        if not math.isfinite(v):  # a finite reading can overflow its scale
            return Gap("not_a_number", node.node, f"{v} after scale and offset")
    nu = len(plant.u)
    return Sample(tuple(values[:nu]), tuple(values[nu:]), max(times))


def _check(node: InputNode, r: Reading | None, stale_s: float, t_wall: float) -> Gap | None:
    if r is None:
        return Gap("no_value", node.node)
    if r.status == DISCONNECTED:
        return Gap("plant_disconnected")
    if not r.good:
        return Gap("bad_quality", node.node, r.status)
    if stale_s > 0 and t_wall - r.source_time > stale_s:
        return Gap("stale", node.node, f"{t_wall - r.source_time:.1f} s old > stale_s {stale_s}")
    v = r.value
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return Gap("not_a_number", node.node, repr(v)[:40])
    return None
