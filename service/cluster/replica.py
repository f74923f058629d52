"""One replica of several behind a Zenoh router (SPEC 9): who applies which session, and the
handoff of sessions between replicas through the shared Redis store.

:class:`Replica` joins (:class:`.membership.Membership`), answers the placement the core asks
(``store.placement``, ``bridge.placement``), and runs one reconcile task that, after every
change of the view (and every ``RECONCILE_S``), moves sessions to where the view says:

- **Owner tokens.** For each session it holds, the replica declares the liveliness token
  ``evap/<sid>/@owner/<replica>``; every replica watches ``evap/*/@owner/*`` and logs and
  counts (``evap_cluster_two_owners_total``) a session seen with two owners.
- **Release** (a session this replica holds that the view gives to another): its samples
  go to the ring of foreign samples from the moment the view changed (the bridge checks the
  placement), what the inbox and the queue hold is applied (it arrived while the session was
  ours; a joiner counts in the view only once every sample routed here before its subscriber
  existed has arrived: :mod:`.membership`), one snapshot is written (with the router's stamp
  of the last applied sample, ``released``), then the session is closed here, the store
  forgets its generation, and the owner token goes.
- **Take** (a session the view gives to this replica that it does not hold: named by a
  sample, by the store's index or by another replica's owner token): its samples are held in
  the ring; once no other replica holds its owner token (released, or its replica gone) or
  ``EVAP_HANDOFF_WAIT_S`` passed, ``RedisStore.take`` claims it (a newer generation: a stale
  owner's writes are refused from now on) and loads the record, the session is restored, and
  the kept samples stamped after the record's stamp are applied in the router's order. A
  record not written by a release (its owner was killed, or its last snapshot failed) is
  reported on ``evap/<id>/error`` as a crash restart is.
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

The core never imports this module; the app wires it when ``EVAP_REPLICA_ID`` is set.
May import Zenoh, the core's session store and bridge, the Redis store, :mod:`.membership`
and :mod:`.claim`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import time
from typing import TYPE_CHECKING

import zenoh

from service.cluster.claim import IdClaim
from service.cluster.membership import Membership, View
from service.cluster.ownership import REPLICA_ID

if TYPE_CHECKING:
    from service.core.metrics import Metrics
    from service.core.sessions import Session, SessionStore
    from service.settings import Settings
    from service.state.redis import RedisStore
    from service.state.snapshotter import Snapshotter
    from service.zenoh.bridge import ZenohBridge

log = logging.getLogger("evap.cluster")

OWNERS_KEY = "evap/*/@owner/*"
RECONCILE_S = 0.25  # the reconcile task runs at least this often (owner tokens, new sessions)
KNOWN_REFRESH_S = 2.0  # the store's index is read again at least this often
GET_TIMEOUT_S = 2.0  # the start's liveliness get of the owner tokens
RELEASE_IDLE_S = 5.0  # how long a release waits for a session's queue to be applied


def owner_key(sid: str, replica_id: str) -> str:
    return f"evap/{sid}/@owner/{replica_id}"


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
        self.settings = settings
        self.z = session
        self.sessions = sessions
        self.bridge = bridge
        self.snapshotter = snapshotter
        self.state = state
        self.metrics = metrics
        self.membership = Membership(session, settings.replica_id, on_change=self._on_change)
        self.replica_id = self.membership.replica_id
        bridge.placement = _Joining(self.replica_id)
        bridge.admit = self._admit
        self._tokens: dict[str, object] = {}  # sid -> our owner token
        self._owners: dict[str, set[str]] = {}  # sid -> replicas whose owner token we see
        self._holding: dict[str, float] = {}  # sid -> monotonic time it was held for a take
        self._known: set[str] = set()  # the store's index, as last read
        self._known_at = 0.0
        self._wake = asyncio.Event()
        self._task: asyncio.Task | None = None
        self._owner_sub = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.ready = False  # the first reconcile after joining is done
        self.two_owners: set[str] = set()
        self._unfit: set[str] = set()  # records this replica cannot restore (left alone)
        self.isolated = False  # the link to the router is down: this replica owns nothing
        self._transports = None
        self._rejoining: asyncio.Task | None = None
        # the id's claim in Redis (.claim); lost to another process: this one stops
        self.claim = IdClaim(state, self.replica_id, on_lost=self._claim_lost_thread)
        self._suspect: set[str] = set()  # held here, another owner seen: superseded?

    # --- life cycle ---------------------------------------------------------------------
    async def start(self) -> View:
        """Claim the id in Redis, watch owner tokens, join (:class:`ClusterError` if
        refused, nothing left claimed or declared), then reconcile."""
        self._loop = asyncio.get_running_loop()
        # Before anything is declared: of two processes started at once with one id, the one
        # that loses the claim stops here (the liveliness check cannot tell them apart).
        await asyncio.to_thread(self.claim.acquire)
        self.state.on_fenced = self._on_fenced_thread
        try:
            self._owner_sub = self.z.liveliness().declare_subscriber(
                OWNERS_KEY, self._on_owner_token, history=True)
        except BaseException:
            await asyncio.to_thread(self.claim.release)
            raise
        try:
            # The owner tokens live now, before any take-over is decided: the subscriber's
            # history arrives when it arrives, a get answers once every router has.
            for sid, rid in await asyncio.to_thread(self._owners_now):
                self._owners.setdefault(sid, set()).add(rid)
            view = await self.membership.start()
        except BaseException:
            await asyncio.to_thread(self._owner_sub.undeclare)
            await asyncio.to_thread(self.claim.release)
            raise
        self.claim.start()
        self._transports = self.z.info.declare_transport_events_listener(self._on_transport)
        self.bridge.placement = self.sessions.placement = self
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
        self.state.release(list(self._tokens))
        for sid in list(self._tokens):
            self._undeclare(sid)
        if self._transports is not None:
            self._transports.undeclare()
            self._transports = None
        await self.membership.close()
        if self._owner_sub is not None:
            await asyncio.to_thread(self._owner_sub.undeclare)
            self._owner_sub = None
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
        if sid in self._unfit:
            return False
        if self._owners.get(sid, set()) - {self.replica_id} or \
                await asyncio.to_thread(self.state.has, sid):
            self._admit(sid)
            return True
        return False

    def taking(self, sid: str) -> bool:
        """Whether ``sid`` is held here for a take-over (its requests: retry in a moment)."""
        return sid in self._holding

    def status(self) -> dict:
        v = self.membership.view
        return {"replica": self.replica_id, "epoch": v.epoch, "members": sorted(v.members),
                "digest": v.digest, "owned": len(self._tokens), "taking": len(self._holding),
                "isolated": self.isolated, "ready": self.ready and not self.isolated}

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
            for sid, rid in await asyncio.to_thread(self._owners_now):  # theirs, too
                self._owners.setdefault(sid, set()).add(rid)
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
        self._known_at = 0.0  # read the store's index again before deciding
        self._wake.set()

    def _admit(self, sid: str) -> bool:
        """The bridge, on the loop, for a sample of a local session not open here: hold it in
        the ring and take the session over (it may have a record or another owner)."""
        if sid not in self._holding and sid not in self._unfit:
            self._holding[sid] = time.monotonic()
            self.bridge.held.add(sid)
            self._wake.set()
        return False

    def _owners_now(self) -> list[tuple[str, str]]:
        """(sid, replica) of every owner token a liveliness get finds (blocking)."""
        out = []
        for reply in self.z.liveliness().get(OWNERS_KEY, timeout=GET_TIMEOUT_S):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                if len(parts) == 4 and REPLICA_ID.fullmatch(parts[3]):
                    out.append((parts[1], parts[3]))
        return out

    def _on_owner_token(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: hand (sid, replica, alive) to the loop."""
        parts = str(sample.key_expr).split("/")  # evap/<sid>/@owner/<rid>
        if len(parts) != 4 or not REPLICA_ID.fullmatch(parts[3]):
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with contextlib.suppress(RuntimeError):  # the loop is closed: shutting down
            self._loop.call_soon_threadsafe(self._owner_event, parts[1], parts[3], alive)

    def _owner_event(self, sid: str, rid: str, alive: bool) -> None:
        owners = self._owners.setdefault(sid, set())
        if alive:
            owners.add(rid)
            if rid != self.replica_id and sid in self._tokens:
                self._suspect.add(sid)  # the reconcile asks the store whose claim is newer
            if len(owners) > 1 and sid not in self.two_owners:
                self.two_owners.add(sid)
                self.metrics.cluster_two_owners.inc()
                log.warning("session %s has two owners: %s (expected for a moment while the "
                            "view settles)", sid, ", ".join(sorted(owners)))
        else:
            owners.discard(rid)
            if not owners:
                del self._owners[sid]
        if len(self._owners.get(sid, ())) < 2:
            self.two_owners.discard(sid)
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

    def _on_fenced_thread(self, sids: list[str]) -> None:
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._fenced, list(sids))

    def _fenced(self, sids: list[str]) -> None:
        self.metrics.cluster_fenced.inc(len(sids))
        log.warning("%d sessions were taken over by another replica; closing them here: %s",
                    len(sids), ", ".join(sids[:5]))
        for sid in sids:
            s = self.sessions.find(sid)
            if s is not None:
                self.sessions.hand_over(s, self.membership.owner(sid))
            self._undeclare(sid)

    # --- owner tokens -------------------------------------------------------------------
    def _declare(self, sid: str) -> None:
        if sid not in self._tokens:
            self._tokens[sid] = self.z.liveliness().declare_token(owner_key(sid, self.replica_id))

    def _undeclare(self, sid: str) -> None:
        token = self._tokens.pop(sid, None)
        if token is not None:
            token.undeclare()

    # --- the reconcile task -------------------------------------------------------------
    async def _reconcile_forever(self) -> None:
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), RECONCILE_S)
            self._wake.clear()
            try:
                await self._reconcile()
            except Exception:  # the next round tries again
                log.exception("replica %s: reconcile failed", self.replica_id)
            self.ready = True

    async def _reconcile(self) -> None:
        if self._suspect:
            # Another replica owns a session held here: if it claimed it after us, our copy
            # is stale; close it now rather than at our next write (which comes only with a
            # sample: meanwhile this copy would apply samples that the store never keeps).
            suspect, self._suspect = sorted(self._suspect), set()
            stale = await asyncio.to_thread(self.state.superseded, suspect)
            if stale:
                self._fenced(stale)
        if time.monotonic() - self._known_at > KNOWN_REFRESH_S:
            self._known = await asyncio.to_thread(self.state.stored_ids)
            self._known_at = time.monotonic()
        open_ids = {s.id for s in self.sessions.values() if not s.closed}
        # Sessions this replica should own but does not hold: take them.
        for sid in (self._known | set(self._owners)) - open_ids:
            if self.is_local(sid) and self._ours_after_joins(sid):
                self._admit(sid)
        # Held sessions no longer ours (the view moved on): their samples stay in the ring.
        for sid in [x for x in self._holding if not self.is_local(x)]:
            del self._holding[sid]
            self.bridge.held.discard(sid)
        await self._release([s for s in self.sessions.values()
                             if not s.closed and not self.is_local(s.id)])
        await self._take()
        # Owner tokens follow what is open here (created, deleted, evicted).
        for s in self.sessions.values():
            if not s.closed and self.is_local(s.id):
                self._declare(s.id)
        for sid in [x for x in self._tokens if self.sessions.find(x) is None]:
            self._undeclare(sid)

    async def _release(self, moving: list[Session]) -> None:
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
        kept = self.bridge.count_kept({s.id: s.stamp for s in moving})
        for s in moving:
            if not s.closed:
                self.sessions.hand_over(s, self.membership.owner(s.id))
        self.state.release(ids)
        for sid in ids:
            self._undeclare(sid)
        self.metrics.cluster_handoffs.labels(direction="out").inc(len(ids))
        log.info("replica %s handed over %d sessions (%d of their samples kept here after the "
                 "last one applied)", self.replica_id, len(ids), kept)

    async def _take(self) -> None:
        now = time.monotonic()
        ready, waiting = [], 0
        for sid, since in self._holding.items():
            others = self._owners.get(sid, set()) - {self.replica_id}
            if not self._ours_after_joins(sid):  # a joiner's once synced: wait for the view
                waiting += 1
            elif not others or now - since > self.settings.handoff_wait_s:
                ready.append(sid)
            else:
                waiting += 1
        if not ready:
            return
        records = await asyncio.to_thread(self.state.take, ready)
        fit = []
        for r in records:  # one by one: a record this replica cannot restore stays stored
            problems = self.sessions.check_records([r])
            if problems:
                log.error("replica %s: session %r not taken over (its samples are kept, not "
                          "applied; its record stays in the store): %s", self.replica_id,
                          r.session_id, problems[0])
                self._unfit.add(r.session_id)
                self._holding.pop(r.session_id, None)
                ready.remove(r.session_id)
            else:
                fit.append(r)
        records = fit
        released = [r for r in records if r.extra.get("released")]
        crashed = [r for r in records if not r.extra.get("released")]
        for group, clean in ((released, True), (crashed, False)):
            if group:
                await self.sessions.restore(group, clean)
        self.snapshotter.mark_saved([s for r in records
                                     if (s := self.sessions.find(r.session_id)) is not None])
        replayed = 0
        for sid in ready:
            self._holding.pop(sid, None)
            self.bridge.held.discard(sid)
            s = self.sessions.find(sid)
            n = self.bridge.replay(sid, None if s is None else s.stamp)
            replayed += n
            if s is not None and s.notice_due:
                s.restored["detail"] = (
                    f"the replica that owned this session stopped without handing it over; "
                    f"replica {self.replica_id} restored it as of k={s.restored['at_k']} (its "
                    f"last snapshot) and applied the {n} samples it had kept since: samples "
                    "sent before that replica stopped that neither applied nor kept are lost; "
                    "estimates of the replayed samples may come a second time")
            if self.sessions.find(sid) is not None:
                self._declare(sid)
        self.metrics.cluster_handoffs.labels(direction="in").inc(len(ready))
        self.metrics.cluster_replayed.inc(replayed)
        oldest = self.bridge.oldest_foreign()
        log.info("replica %s took %d sessions (%d restored, %d after a crash; %d kept samples "
                 "applied; %d still waiting for their owner; ring from stamp %s)",
                 self.replica_id, len(ready), len(released), len(crashed), replayed, waiting,
                 None if oldest is None else oldest[0])
