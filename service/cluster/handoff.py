"""Sessions moved between replicas through the shared Redis store (SPEC 9): released by the
replica that owned them, taken by the one the view gives them to.

- **Release** (a session held here that the view gives to another): its samples go to the
  ring from the moment the view changed (the bridge asks the placement), what the inbox and
  the queue hold is applied (it arrived while the session was ours), one snapshot is written
  (with the router's stamp of the last applied sample, ``released``), then the session is
  closed here, the store forgets its generation, and the owner token goes.
- **Take** (a session the view gives here that is not held here): its samples are held in the
  ring; once no other replica holds its owner token or ``EVAP_HANDOFF_WAIT_S`` passed,
  ``RedisStore.take`` claims it (a newer generation fences a stale owner) and loads the
  record, the session is restored, and the kept samples stamped after the record's stamp are
  applied in the router's order. A record not written by a release is reported on
  ``evap/<id>/error`` as a crash restart is.
- **Fenced**: sessions another replica took over are closed here.

Runs on the event loop, from the replica's reconcile task (:meth:`Handoff.reconcile`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from service.core import restore

if TYPE_CHECKING:
    from service.cluster.owners import OwnerTokens
    from service.cluster.ring import SampleRouting
    from service.core.metrics import Metrics
    from service.core.session import Session
    from service.core.sessions import SessionStore
    from service.state.redis import RedisStore
    from service.state.snapshotter import Snapshotter
    from service.zenoh.bridge import ZenohBridge

log = logging.getLogger("evap.cluster")

RELEASE_IDLE_S = 5.0  # how long a release waits for a session's queue to be applied
KNOWN_REFRESH_S = 2.0  # the store's index is read again at least this often


class Handoff:
    def __init__(self, replica_id: str, handoff_wait_s: float, sessions: SessionStore,
                 bridge: ZenohBridge, snapshotter: Snapshotter, state: RedisStore,
                 routing: SampleRouting, tokens: OwnerTokens, metrics: Metrics,
                 owner: Callable[[str], str], is_local: Callable[[str], bool],
                 ours_after_joins: Callable[[str], bool], wake: Callable[[], None]):
        self.replica_id, self.handoff_wait_s = replica_id, handoff_wait_s
        self.sessions, self.bridge, self.snapshotter = sessions, bridge, snapshotter
        self.state, self.routing, self.tokens, self.metrics = state, routing, tokens, metrics
        self._owner, self._is_local, self._wake = owner, is_local, wake
        self._ours_after_joins = ours_after_joins
        self.known: set[str] = set()  # the store's index, as last read
        self.known_at = 0.0  # when (monotonic); 0: read it again before deciding
        self._loop = asyncio.get_running_loop()
        self.holding: dict[str, float] = {}  # sid -> monotonic time it was held for a take
        self.unfit: set[str] = set()  # records this replica cannot restore (left alone)

    async def reconcile(self) -> None:
        """One round: close what another replica took, take what the view gives here and
        release what it gives elsewhere; the owner tokens follow what is open here."""
        if self.tokens.suspect:
            # Another replica owns a session held here: if it claimed it after us, our copy
            # is stale; close it now rather than at our next write (which comes only with a
            # sample: meanwhile this copy would apply samples that the store never keeps).
            suspect, self.tokens.suspect = sorted(self.tokens.suspect), set()
            stale = await asyncio.to_thread(self.state.superseded, suspect)
            if stale:
                self.fenced(stale)
        if time.monotonic() - self.known_at > KNOWN_REFRESH_S:
            self.known = await asyncio.to_thread(self.state.stored_ids)
            self.known_at = time.monotonic()
        open_ids = {s.id for s in self.sessions.values() if not s.closed}
        # Sessions this replica should own but does not hold: take them.
        for sid in (self.known | set(self.tokens.seen)) - open_ids:
            if self._is_local(sid) and self._ours_after_joins(sid):
                self.admit(sid)
        # Held sessions no longer ours (the view moved on): their samples stay in the ring.
        for sid in [x for x in self.holding if not self._is_local(x)]:
            del self.holding[sid]
            self.routing.held.discard(sid)
        await self.release([s for s in self.sessions.values()
                            if not s.closed and not self._is_local(s.id)])
        await self.take()
        # Owner tokens follow what is open here (created, deleted, evicted).
        for s in self.sessions.values():
            if not s.closed and self._is_local(s.id):
                self.tokens.declare(s.id)
        for sid in [x for x in self.tokens.mine if self.sessions.find(x) is None]:
            self.tokens.undeclare(sid)

    def admit(self, sid: str) -> bool:
        """The bridge, on the loop, for a sample of a local session not open here: hold it in
        the ring and take the session over (it may have a record or another owner)."""
        if sid not in self.holding and sid not in self.unfit:
            self.holding[sid] = time.monotonic()
            self.routing.held.add(sid)
            self._wake()
        return False

    def on_fenced(self, sids: list[str]) -> None:
        """The store's thread: writes of ``sids`` were refused (another replica's newer
        claim); they are closed on the loop."""
        with contextlib.suppress(RuntimeError):  # the loop is closed: shutting down
            self._loop.call_soon_threadsafe(self.fenced, list(sids))

    def fenced(self, sids: list[str]) -> None:
        self.metrics.cluster_fenced.inc(len(sids))
        log.warning("%d sessions were taken over by another replica; closing them here: %s",
                    len(sids), ", ".join(sids[:5]))
        for sid in sids:
            s = self.sessions.find(sid)
            if s is not None:
                self.sessions.hand_over(s, self._owner(sid))
            self.tokens.undeclare(sid)

    async def release(self, moving: list[Session]) -> None:
        if not moving:
            return
        # What the Zenoh thread accepted while these were ours is applied first (it may have
        # come before the new owner's subscriber existed); from the view change on, their
        # samples go to the ring.
        self.bridge.drain_inbox()
        deadline = time.monotonic() + RELEASE_IDLE_S
        while any(not s.queue.idle for s in moving) and time.monotonic() < deadline:
            await asyncio.sleep(0.005)
        for s in moving:
            s.released = True
        ids = {s.id for s in moving}
        written = await self.snapshotter.snapshot(only=ids)
        if written < len([s for s in moving if s.filter is not None]):
            for s in moving:
                s.released = False
            log.error("replica %s: %d sessions not handed over (their snapshot was not "
                      "written: %s); retrying", self.replica_id, len(moving),
                      self.snapshotter.last_error)
            return
        # Diagnostics: the samples kept here after each one's last applied; the new owner's
        # "kept samples applied" should match (a handoff that loses samples shows here).
        kept = self.routing.count_kept({s.id: s.stamp for s in moving})
        for s in moving:
            if not s.closed:
                self.sessions.hand_over(s, self._owner(s.id))
        self.state.release(ids)
        for sid in ids:
            self.tokens.undeclare(sid)
        self.metrics.cluster_handoffs.labels(direction="out").inc(len(ids))
        log.info("replica %s handed over %d sessions (%d of their samples kept here after the "
                 "last one applied)", self.replica_id, len(ids), kept)

    async def take(self) -> None:
        now = time.monotonic()
        ready, waiting = [], 0
        for sid, since in self.holding.items():
            if not self._ours_after_joins(sid):  # a joiner's once synced: wait for the view
                waiting += 1
            elif not self.tokens.others(sid) or now - since > self.handoff_wait_s:
                ready.append(sid)
            else:
                waiting += 1
        if not ready:
            return
        records = await asyncio.to_thread(self.state.take, ready)
        fit = []
        for r in records:  # one by one: a record this replica cannot restore stays stored
            problems = restore.check_records(self.sessions, [r])
            if problems:
                log.error("replica %s: session %r not taken over (its samples are kept, not "
                          "applied; its record stays in the store): %s", self.replica_id,
                          r.session_id, problems[0])
                self.unfit.add(r.session_id)
                self.holding.pop(r.session_id, None)
                ready.remove(r.session_id)
            else:
                fit.append(r)
        records = fit
        released = [r for r in records if r.extra.get("released")]
        crashed = [r for r in records if not r.extra.get("released")]
        for group, clean in ((released, True), (crashed, False)):
            if group:
                await restore.restore(self.sessions, group, clean)
        self.snapshotter.mark_saved([s for r in records
                                     if (s := self.sessions.find(r.session_id)) is not None])
        replayed = sum(self._taken(sid) for sid in ready)
        self.metrics.cluster_handoffs.labels(direction="in").inc(len(ready))
        self.metrics.cluster_replayed.inc(replayed)
        oldest = self.routing.oldest()
        log.info("replica %s took %d sessions (%d restored, %d after a crash; %d kept samples "
                 "applied; %d still waiting for their owner; ring from stamp %s)",
                 self.replica_id, len(ready), len(released), len(crashed), replayed, waiting,
                 None if oldest is None else oldest[0])

    def _taken(self, sid: str) -> int:
        """``sid`` is this replica's now: replay its kept samples, declare its owner token;
        returns how many samples were replayed."""
        self.holding.pop(sid, None)
        self.routing.held.discard(sid)
        s = self.sessions.find(sid)
        n = self.routing.replay(sid, None if s is None else s.stamp, self.bridge.apply)
        if s is not None and s.notice_due:
            s.restored["detail"] = (
                f"the replica that owned this session stopped without handing it over; "
                f"replica {self.replica_id} restored it as of k={s.restored['at_k']} (its "
                f"last snapshot) and applied the {n} samples it had kept since: samples "
                "sent before that replica stopped that neither applied nor kept are lost; "
                "estimates of the replayed samples may come a second time")
        if self.sessions.find(sid) is not None:
            self.tokens.declare(sid)
        return n
