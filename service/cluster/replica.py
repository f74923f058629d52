"""One replica of several behind a Zenoh router (SPEC 9): who applies which session.

:class:`Replica` joins (:class:`.membership.Membership`), answers the placement the core asks
(``store.placement``, the bridge's ``routing.placement``), reacts to the view and to the link
to the router, and runs one reconcile task that, after every change of the view (and every
``RECONCILE_S``), moves sessions to where the view says through its parts:

- :mod:`.owners`: the owner tokens ``evap/<sid>/@owner/<replica>`` it declares and watches;
- :mod:`.handoff`: the release of sessions the view gives to another replica, the take of
  those it gives here, the closing of sessions fenced by another replica's newer claim;
- :mod:`.ring`: the samples the bridge keeps instead of applying, replayed by a take.

- **Isolated**: the link to the router is down: alone in its view, the replica would claim
  every session; it owns none until the link is back and its view is whole again.
- **SIGTERM**: the drain (intake stops, the queue is applied), the final snapshot of every
  session marked released, then :meth:`Replica.close` withdraws the owner tokens and the
  replica's token: the others take its sessions by the same steps.
- **Fenced**: a write the store refused (``on_fenced``) means another replica took those
  sessions over; they are closed here (``evap_cluster_fenced_total``). So are the sessions
  held here whose owner token another replica declared and whose stored generation is newer
  than ours (``RedisStore.superseded``, asked at once, not at the next write).
- **The id**: claimed in Redis (:mod:`.claim`) before anything is declared in Zenoh, so of
  two processes started at once with one id exactly one starts; released after the token.
  A replica whose claim another process took (ours lapsed: frozen, or Redis away, for 5 s)
  owns nothing from then on and stops itself (SIGTERM to its own process).

The core never imports this module; :mod:`.start` wires it when ``EVAP_REPLICA_ID`` is set.
May import Zenoh, the core's session store and bridge, the Redis store and this package.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
from typing import TYPE_CHECKING

import zenoh

from service.cluster.claim import IdClaim
from service.cluster.handoff import Handoff
from service.cluster.membership import Membership, View
from service.cluster.owners import OwnerTokens
from service.cluster.ring import SampleRouting

if TYPE_CHECKING:
    from service.core.metrics import Metrics
    from service.core.sessions import SessionStore
    from service.settings import Settings
    from service.state.redis import RedisStore
    from service.state.snapshotter import Snapshotter
    from service.zenoh.bridge import ZenohBridge

log = logging.getLogger("evap.cluster")

RECONCILE_S = 0.25  # the reconcile task runs at least this often (owner tokens, new sessions)
class _Joining:
    """The placement before the view exists: nothing is local (samples go to the ring)."""

    def __init__(self, replica_id: str):
        self.replica_id, self.epoch = replica_id, 0

    def owner(self, session_id: str) -> str:
        return ""

    def is_local(self, session_id: str) -> bool:
        return False


class Replica:
    def __init__(self, settings: Settings, session: zenoh.Session, sessions: SessionStore,
                 bridge: ZenohBridge, snapshotter: Snapshotter, state: RedisStore,
                 metrics: Metrics):
        self.z, self.sessions, self.state, self.metrics = session, sessions, state, metrics
        self.membership = Membership(session, settings.replica_id, on_change=self._on_change)
        self.replica_id = self.membership.replica_id
        self._wake = asyncio.Event()
        # the bridge's say-so over samples, and the ring of those it keeps (handed to the
        # bridge when it starts on this replica's session: service.cluster.start)
        self.routing = SampleRouting(_Joining(self.replica_id),
                                     lambda sid: self.handoff.admit(sid),
                                     settings.foreign_ring, metrics)
        self.tokens = OwnerTokens(session, self.replica_id, metrics, self._wake.set)
        self.handoff = Handoff(self.replica_id, settings.handoff_wait_s, sessions, bridge,
                               snapshotter, state, self.routing, self.tokens, metrics,
                               self.membership.owner, self.is_local, self._ours_after_joins,
                               self._wake.set)
        self._task: asyncio.Task | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.ready = False  # the first reconcile after joining is done
        self.isolated = False  # the link to the router is down: this replica owns nothing
        self._transports = None
        self._rejoining: asyncio.Task | None = None
        # the id's claim in Redis (.claim); lost to another process: this one stops
        self.claim = IdClaim(state, self.replica_id, on_lost=self._claim_lost_thread)

    # --- life cycle ---------------------------------------------------------------------
    async def start(self) -> View:
        """Claim the id in Redis, watch owner tokens, join (:class:`ClusterError` if
        refused, nothing left claimed or declared), then reconcile."""
        self._loop = asyncio.get_running_loop()
        # Before anything is declared: of two processes started at once with one id, the one
        # that loses the claim stops here (the liveliness check cannot tell them apart).
        await asyncio.to_thread(self.claim.acquire)
        self.state.on_fenced = self.handoff.on_fenced
        try:
            await self.tokens.watch()
        except BaseException:
            await asyncio.to_thread(self.claim.release)
            raise
        try:
            # The owner tokens live now, before any take-over is decided: the subscriber's
            # history arrives when it arrives, a get answers once every router has.
            await self.tokens.read_now()
            view = await self.membership.start()
        except BaseException:
            await self.tokens.close()
            await asyncio.to_thread(self.claim.release)
            raise
        self.claim.start()
        self._transports = self.z.info.declare_transport_events_listener(self._on_transport)
        self.routing.placement = self.sessions.placement = self
        self._task = self._loop.create_task(self._reconcile_forever())
        return view

    async def stop_moving(self, released: bool = False) -> None:
        """Stop the reconcile task (shutdown: no handoff runs while the final snapshot is
        taken); ``released`` (the drain applied everything): mark every session so, so that
        its final snapshot hands it over cleanly."""
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
        if released:
            for s in self.sessions.values():
                s.released = True

    async def close(self) -> None:
        """After the final snapshot: forget the generations, withdraw the owner tokens and
        then this replica's token (the others take its sessions over)."""
        await self.stop_moving()
        self.state.release(list(self.tokens.mine))
        self.tokens.withdraw_all()
        if self._transports is not None:
            self._transports.undeclare()
            self._transports = None
        await self.membership.close()
        await self.tokens.close()
        await asyncio.to_thread(self.claim.release)  # after the token: the id is free now

    def members(self) -> frozenset[str]:
        return self.membership.view.members

    def holds(self, sid: str) -> bool:
        return self.sessions.find(sid) is not None

    def forwarded(self) -> None:
        self.metrics.cluster_forwarded.inc()

    async def hold_if_known(self, sid: str) -> bool:
        """A session of ours not open here: if another replica holds its owner token or the
        store has its record, hold it for a take-over (True)."""
        if sid in self.handoff.unfit:
            return False
        if self.tokens.others(sid) or await asyncio.to_thread(self.state.has, sid):
            self.handoff.admit(sid)
            return True
        return False

    def taking(self, sid: str) -> bool:
        """Whether ``sid`` is held here for a take-over (its requests: retry in a moment)."""
        return sid in self.handoff.holding

    def status(self) -> dict:
        v = self.membership.view
        return {"replica": self.replica_id, "epoch": v.epoch, "members": sorted(v.members),
                "digest": v.digest, "owned": len(self.tokens.mine),
                "taking": len(self.handoff.holding), "isolated": self.isolated,
                "ready": self.ready and not self.isolated}

    # --- Placement (the core's question), isolation --------------------------------------
    @property
    def epoch(self) -> int:
        return self.membership.epoch

    def owner(self, session_id: str) -> str:
        return self.membership.owner(session_id)

    def is_local(self, session_id: str) -> bool:
        """Ours by the view, unless the router link is down: alone in its view, an isolated
        replica would claim every session; it owns none until the link is back."""
        return not self.isolated and self.membership.is_local(session_id)

    def _on_transport(self, event) -> None:
        """Zenoh thread: the transport to the router opened or closed."""
        if event.transport.whatami != zenoh.WhatAmI.ROUTER:
            return
        up = event.kind == zenoh.SampleKind.PUT
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._router_link, up)

    def _router_link(self, up: bool) -> None:
        if not up:
            if not self.isolated:
                self.isolated = True
                log.error("replica %s: lost the router; owning no session (its sessions are "
                          "snapshotted and released) until the link is back", self.replica_id)
            self._wake.set()
        elif self.isolated:
            task = self._loop.create_task(self._rejoin())
            self._rejoining = task  # kept: a task nobody holds may be collected

    async def _rejoin(self) -> None:
        """The link is back: the view made whole again (the others' tokens) before this
        replica owns by it, or it would claim every session for a moment."""
        try:
            view = await self.membership.resync()
            await self.tokens.read_now()  # theirs, too
        except Exception:
            log.exception("replica %s: resync after the router came back failed",
                          self.replica_id)
            return
        self.isolated = False
        log.warning("replica %s: the router is back; owning by the view %s again",
                    self.replica_id, sorted(view.members))
        self._wake.set()

    def _ours_after_joins(self, sid: str) -> bool:
        """Ours also once the replicas being synced join (:mod:`.membership`): a session such
        a joiner will own is not taken here meanwhile; it would be released again at once,
        and two replicas back from losing the router would each take everything (seen: each
        claimed all 16 sessions, and a stale claim's owner was fenced mid-stream)."""
        return self.membership.owner_after_joins(sid) == self.replica_id

    # --- callbacks ----------------------------------------------------------------------
    def _on_change(self, view: View, joined: frozenset[str], left: frozenset[str]) -> None:
        self.handoff.known_at = 0.0  # read the store's index again before deciding
        self._wake.set()

    def _claim_lost_thread(self) -> None:
        """The claim's thread: another process holds this replica's id (ours lapsed while
        this one was frozen or cut off from Redis, and that one started meanwhile). Two
        replicas with one id would own the same sessions; the one that lost the claim goes:
        it owns nothing from now on and stops as on SIGTERM (its writes of sessions the other
        took are fenced)."""
        with contextlib.suppress(RuntimeError):  # the loop is closed: stopping already
            self._loop.call_soon_threadsafe(self._claim_lost)

    def _claim_lost(self) -> None:
        self.isolated = True
        self._wake.set()
        log.error("replica %s: stopping, another process runs with this EVAP_REPLICA_ID now",
                  self.replica_id)
        os.kill(os.getpid(), signal.SIGTERM)  # the server's own graceful stop

    # --- the reconcile task -------------------------------------------------------------
    async def _reconcile_forever(self) -> None:
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), RECONCILE_S)
            self._wake.clear()
            try:
                await self.handoff.reconcile()
            except Exception:  # the next round tries again
                log.exception("replica %s: reconcile failed", self.replica_id)
            self.ready = True
