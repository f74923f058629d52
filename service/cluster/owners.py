"""Owner tokens (SPEC 9): the liveliness token ``evap/<sid>/@owner/<replica>`` this replica
declares for each session it holds, and its watch of every replica's.

A session seen with two owners is logged and counted (``evap_cluster_two_owners_total``;
expected for a moment while a view settles); one held here whose token another replica
declared is marked ``suspect`` (the reconcile asks the store whose claim is newer).
The Zenoh thread's callbacks only hand their event to the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from typing import TYPE_CHECKING

import zenoh

from service.cluster.ownership import REPLICA_ID

if TYPE_CHECKING:
    from service.core.metrics import Metrics

log = logging.getLogger("evap.cluster")

OWNERS_KEY = "evap/*/@owner/*"
GET_TIMEOUT_S = 2.0  # the liveliness get of the owner tokens (at the start, after a rejoin)


def owner_key(sid: str, replica_id: str) -> str:
    return f"evap/{sid}/@owner/{replica_id}"


class OwnerTokens:
    def __init__(self, z: zenoh.Session, replica_id: str, metrics: Metrics,
                 wake: Callable[[], None]):
        self.z, self.replica_id, self.metrics = z, replica_id, metrics
        self._wake = wake  # something changed: the replica reconciles
        self.mine: dict[str, object] = {}  # sid -> our owner token
        self.seen: dict[str, set[str]] = {}  # sid -> replicas whose owner token we see
        self.two_owners: set[str] = set()
        self.suspect: set[str] = set()  # held here, another owner seen: superseded?
        self._sub = None
        self._loop: asyncio.AbstractEventLoop | None = None

    def others(self, sid: str) -> set[str]:
        """The other replicas whose owner token of ``sid`` is alive."""
        return self.seen.get(sid, set()) - {self.replica_id}

    async def watch(self) -> None:
        """Subscribe to every owner token (with its history)."""
        self._loop = asyncio.get_running_loop()
        self._sub = self.z.liveliness().declare_subscriber(OWNERS_KEY, self._on_token,
                                                           history=True)

    async def read_now(self) -> None:
        """The owner tokens alive now, read with a liveliness get: the subscriber's history
        arrives when it arrives, a get answers once every router has."""
        for sid, rid in await asyncio.to_thread(self._owners_now):
            self.seen.setdefault(sid, set()).add(rid)

    def withdraw_all(self) -> None:
        """Undeclare every owner token of this replica."""
        for sid in list(self.mine):
            self.undeclare(sid)

    async def close(self) -> None:
        """Stop watching the owner tokens."""
        if self._sub is not None:
            await asyncio.to_thread(self._sub.undeclare)
            self._sub = None

    def declare(self, sid: str) -> None:
        if sid not in self.mine:
            self.mine[sid] = self.z.liveliness().declare_token(owner_key(sid, self.replica_id))

    def undeclare(self, sid: str) -> None:
        token = self.mine.pop(sid, None)
        if token is not None:
            token.undeclare()

    def _owners_now(self) -> list[tuple[str, str]]:
        """(sid, replica) of every owner token a liveliness get finds (blocking)."""
        out = []
        for reply in self.z.liveliness().get(OWNERS_KEY, timeout=GET_TIMEOUT_S):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                if len(parts) == 4 and REPLICA_ID.fullmatch(parts[3]):
                    out.append((parts[1], parts[3]))
        return out

    def _on_token(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: hand (sid, replica, alive) to the loop."""
        parts = str(sample.key_expr).split("/")  # evap/<sid>/@owner/<rid>
        if len(parts) != 4 or not REPLICA_ID.fullmatch(parts[3]):
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with contextlib.suppress(RuntimeError):  # the loop is closed: shutting down
            self._loop.call_soon_threadsafe(self._event, parts[1], parts[3], alive)

    def _event(self, sid: str, rid: str, alive: bool) -> None:
        owners = self.seen.setdefault(sid, set())
        if alive:
            owners.add(rid)
            if rid != self.replica_id and sid in self.mine:
                self.suspect.add(sid)  # the reconcile asks the store whose claim is newer
            if len(owners) > 1 and sid not in self.two_owners:
                self.two_owners.add(sid)
                self.metrics.cluster_two_owners.inc()
                log.warning("session %s has two owners: %s (expected for a moment while the "
                            "view settles)", sid, ", ".join(sorted(owners)))
        else:
            owners.discard(rid)
            if not owners:
                del self.seen[sid]
        if len(self.seen.get(sid, ())) < 2:
            self.two_owners.discard(sid)
        self._wake()
