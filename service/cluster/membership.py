"""The live replicas, as one replica sees them: Zenoh liveliness behind a router (SPEC 9).

Each replica declares the liveliness token ``evap/@replicas/<id>`` and watches
``evap/@replicas/*`` with a liveliness subscriber (no history, ``GET_NOTE``). The router
withdraws a token when its replica closes its session (SIGTERM: at once), when the link drops
(SIGKILL: the kernel closes the socket) or when the replica's lease lapses (it froze). The set of
live ids is the :class:`View`; its ``epoch`` grows by one on every change.
:class:`Membership` answers :class:`service.core.placement.Placement` from the view: a session's
owner is the rendezvous winner among the live replicas (:mod:`.ownership`).

Start (:meth:`Membership.start`), in this order, so that no change is missed and none is
applied twice: the subscriber; a liveliness get of ``evap/@replicas/*`` (the replicas live
now; a reply for our own id means another process has it: refused, nothing declared; a
get the router leaves unanswered is asked again, and after ``GET_TRIES`` refused too);
the queryable ``evap/@replicas/<id>/sync``; then our token. ``start`` returns with every
replica that answered the get in the view.

**A replica that joins later counts once it answered a sync query** (a get of its
``evap/@replicas/<id>/sync``), not when its token is seen. Why: the router sends
declarations (the token) at Zenoh's control priority, ahead of the data it has already
queued for us, so the token can overtake samples routed to us *before* the joiner's
subscriber existed; counted at once, the joiner would own their sessions here before they
arrived, and those samples would be in no replica's hands (this replica rings them, the
joiner never got them: found losing 44 samples of each of 17 sessions when a loaded replica
was 1.4 s behind). The sync reply travels at the data priority behind every sample the router
queued for us before it; the joiner's subscriber was declared before its queryable, so every
sample routed after the reply's query reaches the joiner too. A joiner that does not answer
within ``SYNC_TIMEOUT_S`` is counted anyway (logged). :meth:`Membership.resync` (after the
router link came back) counts the live replicas at once: an isolated replica owns nothing.

Threads: the subscriber callback runs on a Zenoh thread. It only reads the key and kind
and hands them to the asyncio loop with ``loop.call_soon_threadsafe``; it never blocks and
never calls Zenoh. The view changes, and ``on_change`` runs, on the loop only.

The epoch is this replica's own counter (not agreed between replicas); ``View.digest``
names the member set alike in every process, so two replicas can tell whether they agree.

May import Zenoh, :mod:`.ownership` and the standard library; the core never imports it.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from service.cluster.ownership import REPLICA_ID, check_replica_id, owner

log = logging.getLogger("evap.cluster")

REPLICAS_PREFIX = "evap/@replicas/"
REPLICAS_KEY = REPLICAS_PREFIX + "*"
MAX_REPLICAS = 256  # tokens beyond this are ignored (and logged): the view stays bounded
SYNC_TIMEOUT_S = 10.0  # a joiner that answers no sync query within this is counted anyway
# The join's liveliness get is tried this many times, its timeout doubling from
# ``get_timeout_s``: the router answers one in about a millisecond, so a get that runs into
# its timeout went unanswered (a loaded router), and "no replies" then says nothing.
GET_TRIES = 3
# GET_NOTE. The subscriber of replica tokens is declared without history; the replicas live
# at the start come from a liveliness get alone. In a client session with a liveliness
# subscriber *with* history on the same keys, Zenoh (1.10) answers a liveliness get from the
# session itself, at once, before the history arrived: often empty. On a busy machine the
# history then came too late for the join's check, and a twin of a live replica joined
# (tests/test_cluster_membership.py, every_join_reads_the_live_replicas_at_the_router). The
# subscriber is declared first, so that no change after the get is missed. (The owner
# tokens' subscriber keeps its history: there the get's answer is not final, and the history
# completes it; service/cluster/owners.py.)


class ClusterError(Exception):
    """This replica cannot join as asked; the message says what to change."""


class DuplicateReplicaError(ClusterError):
    """Another live process already holds this replica id."""


@dataclass(frozen=True)
class View:
    """The live replicas as this replica sees them, and how many changes it has seen."""

    members: frozenset[str]
    epoch: int

    @property
    def digest(self) -> str:
        """A short name of the member set, the same in every process that sees the same set."""
        return hashlib.blake2b("\n".join(sorted(self.members)).encode(),
                               digest_size=6).hexdigest()


def token_key(replica_id: str) -> str:
    return REPLICAS_PREFIX + replica_id


def sync_key(replica_id: str) -> str:
    """The queryable a replica answers so that the others count it in (module docstring)."""
    return f"{REPLICAS_PREFIX}{replica_id}/sync"


def open_client(conf: zenoh.Config, connect: list[str]) -> zenoh.Session:
    """``zenoh.open(conf)`` for a replica; :class:`ClusterError` that says what to do if no
    router answers on ``connect``."""
    if not connect:
        raise ClusterError("no Zenoh router to connect to: set EVAP_ZENOH_CONNECT to the "
                           "endpoint of `python -m service.router --listen ...`")
    try:
        return zenoh.open(conf)
    except Exception as exc:  # zenoh.ZError "Unable to connect to any of [...]"
        raise ClusterError(
            f"cannot reach the Zenoh router at {', '.join(connect)} ({exc}); start it with "
            "`python -m service.router --listen ENDPOINT` or fix EVAP_ZENOH_CONNECT") from None


class Membership:
    """This replica's token and its view of the others; a :class:`Placement` for the core.

    ``on_change(view, joined, left)`` runs on the event loop for the first view (epoch 1,
    everyone joined) and after each change (``joined`` and ``left`` are sets of ids); it may
    do anything a loop callback may, but not block.
    """

    def __init__(self, session: zenoh.Session, replica_id: str, *,
                 on_change: Callable[[View, frozenset[str], frozenset[str]], None] | None = None,
                 get_timeout_s: float = 2.0):
        self.session = session
        try:
            self._replica_id = check_replica_id(replica_id)
        except ValueError as exc:
            raise ClusterError(str(exc)) from None
        self.on_change = on_change
        self.get_timeout_s = get_timeout_s
        self.view = View(frozenset(), 0)
        self._seen: dict[str, bool] = {}  # id -> alive, by the subscriber's latest event
        self._started = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sub = None
        self._token = None
        self._queryable = None
        self._syncing: dict[str, int] = {}  # joiner id -> its sync query in flight
        self._sync_n = 0

    # --- Placement ----------------------------------------------------------------------
    @property
    def replica_id(self) -> str:
        return self._replica_id

    @property
    def epoch(self) -> int:
        return self.view.epoch

    def owner(self, session_id: str) -> str:
        # Our own id is in the view from start to close, so there is always an owner.
        return owner(session_id, self.view.members) or self._replica_id

    def is_local(self, session_id: str) -> bool:
        return self.owner(session_id) == self._replica_id

    def owner_after_joins(self, session_id: str) -> str:
        """The owner once the replicas being synced (seen, not yet counted) join too."""
        return owner(session_id, self.view.members | self._syncing.keys()) or self._replica_id

    # --- life cycle ---------------------------------------------------------------------
    async def start(self) -> View:
        """Join: subscribe, check that our id is free, declare our token (module docstring).

        :class:`ClusterError` if the session has no router, :class:`DuplicateReplicaError`
        if another live process holds our id; nothing stays declared after either.
        """
        self._loop = asyncio.get_running_loop()
        if not self.session.info.routers_zid():
            raise ClusterError("the Zenoh session is not connected to a router: run replicas "
                               "with EVAP_ZENOH_MODE=client and EVAP_ZENOH_CONNECT=<router>")
        # No history: the get below reads the tokens live now (GET_NOTE).
        self._sub = self.session.liveliness().declare_subscriber(REPLICAS_KEY, self._on_token)
        try:
            alive = await self._live_at_join()
            if self._replica_id in alive or self._seen.get(self._replica_id):
                raise DuplicateReplicaError(
                    f"replica id {self._replica_id!r} is already live (another process holds "
                    f"the token {token_key(self._replica_id)}): give each replica its own "
                    "EVAP_REPLICA_ID, or stop the other one first")
            # Before the token: whoever sees the token can sync with us (module docstring).
            self._queryable = self.session.declare_queryable(sync_key(self._replica_id),
                                                             self._on_sync_query)
            self._token = self.session.liveliness().declare_token(token_key(self._replica_id))
        except BaseException:
            if self._queryable is not None:
                self._queryable.undeclare()
                self._queryable = None
            await asyncio.to_thread(self._sub.undeclare)
            self._sub = None
            raise
        # The get's answers count unless the subscriber has since said otherwise.
        for rid in alive:
            self._seen.setdefault(rid, True)
        self._seen[self._replica_id] = True
        self._started = True
        self._update()
        log.info("replica %s joined: view %s (epoch %d)", self._replica_id,
                 sorted(self.view.members), self.view.epoch)
        return self.view

    async def close(self) -> None:
        """Withdraw our token first (the others see us gone at once), then stop watching."""
        self._started = False
        self._syncing.clear()
        if self._token is not None:
            await asyncio.to_thread(self._token.undeclare)
            self._token = None
        if self._queryable is not None:
            await asyncio.to_thread(self._queryable.undeclare)
            self._queryable = None
        if self._sub is not None:
            await asyncio.to_thread(self._sub.undeclare)
            self._sub = None
        log.info("replica %s withdrew its token", self._replica_id)

    async def resync(self) -> View:
        """After the link to the router came back: the replicas live now (a liveliness get)
        join the view, so that the view is whole before this replica owns by it again."""
        alive, answered = await asyncio.to_thread(self._live_now, self.get_timeout_s)
        if not answered:
            log.warning("the router did not answer the liveliness get within %.1f s: the view "
                        "has the replicas that answered and those the subscriber sees",
                        self.get_timeout_s)
        for rid in alive:
            self._apply(rid, True, sync=False)
        return self.view

    async def _live_at_join(self) -> set[str]:
        """The live ids from a get the router answered; :class:`ClusterError` if none was
        answered in ``GET_TRIES`` tries (joining on no answer could take a live id)."""
        timeout = self.get_timeout_s
        for _ in range(GET_TRIES):
            alive, answered = await asyncio.to_thread(self._live_now, timeout)
            if answered:
                return alive
            log.warning("the router did not answer the liveliness get within %.1f s; asking "
                        "again", timeout)
            timeout *= 2
        raise ClusterError(
            f"the Zenoh router did not answer which replicas are live ({GET_TRIES} liveliness "
            f"gets, the last waiting {timeout / 2:g} s): it is overloaded or stuck; check it "
            "and start this replica again")

    def _live_now(self, timeout: float) -> tuple[set[str], bool]:
        """(the ids whose tokens answer a liveliness get now, whether the get ended before
        its timeout, i.e. was answered whole). Blocking: run it off the loop."""
        alive = set()
        t0 = time.monotonic()
        for reply in self.session.liveliness().get(REPLICAS_KEY, timeout=timeout):
            if reply.ok is not None:
                rid = str(reply.ok.key_expr).removeprefix(REPLICAS_PREFIX)
                if REPLICA_ID.fullmatch(rid):
                    alive.add(rid)
        # A whole answer ends with the router's final reply, long before the timeout.
        return alive, time.monotonic() - t0 < 0.9 * timeout

    # --- Zenoh thread -------------------------------------------------------------------
    def _on_token(self, sample: zenoh.Sample) -> None:
        """A token appeared or went: hand (id, alive) to the loop; never block, never call
        Zenoh."""
        rid = str(sample.key_expr).removeprefix(REPLICAS_PREFIX)
        alive = sample.kind == zenoh.SampleKind.PUT
        # RuntimeError: the loop is closed, the process is shutting down.
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._apply, rid, alive)

    def _on_sync_query(self, query: zenoh.Query) -> None:
        """Zenoh thread: another replica saw our token; answer from the loop."""
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._answer_sync, query)

    def _answer_sync(self, query: zenoh.Query) -> None:
        try:
            query.reply(query.key_expr, b"")
        except Exception:  # the querier gave up: it counts us in after its timeout
            log.debug("sync reply failed", exc_info=True)

    # --- event loop ---------------------------------------------------------------------
    def _sync(self, rid: str) -> None:
        """Count the joiner ``rid`` in once it answers its sync query (module docstring).
        The reply and the query's end arrive as Zenoh callbacks, handed to the loop; the
        reply's callback runs after those of every sample that arrived before it."""
        self._sync_n += 1
        n = self._syncing[rid] = self._sync_n

        def on_reply(reply) -> None:  # a Zenoh thread
            if reply.ok is not None:
                with contextlib.suppress(RuntimeError):
                    self._loop.call_soon_threadsafe(self._synced, rid, n, True)

        def on_end() -> None:  # a Zenoh thread
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._synced, rid, n, False)

        try:
            self.session.get(sync_key(rid), zenoh.handlers.Callback(on_reply, on_end),
                             timeout=SYNC_TIMEOUT_S)
        except Exception:
            log.exception("sync query to replica %s failed; counting it in", rid)
            self._synced(rid, n, False)

    def _synced(self, rid: str, n: int, answered: bool) -> None:
        if self._syncing.get(rid) != n:  # answered already, gone since, or superseded
            return
        del self._syncing[rid]
        if not answered:
            log.warning("replica %s answered no sync query within %g s; counting it in anyway "
                        "(samples routed just before it joined may be missed)", rid,
                        SYNC_TIMEOUT_S)
        if self._started:
            self._seen[rid] = True
            self._update()

    def _apply(self, rid: str, alive: bool, sync: bool = True) -> None:
        if not REPLICA_ID.fullmatch(rid):
            log.warning("ignoring liveliness token %s%s: not a replica id", REPLICAS_PREFIX, rid)
            return
        if rid == self._replica_id and not alive and self._started:
            # Ours cannot lapse while our session is up; a duplicate that started at the same
            # instant and then left would look like this.
            log.warning("liveliness said replica %s (this one) is gone; keeping it", rid)
            return
        if alive and rid not in self._seen and len(self._seen) >= MAX_REPLICAS:
            log.error("ignoring replica %s: %d replicas already live", rid, MAX_REPLICAS)
            return
        if self._started and alive and sync and not self._seen.get(rid):
            if rid not in self._syncing:  # a joiner: counted once it answers (_synced)
                self._sync(rid)
            return
        self._syncing.pop(rid, None)  # gone, or counted in without a sync (resync)
        self._seen[rid] = alive
        if self._started:
            if not alive:
                del self._seen[rid]  # kept before start only, to overrule the get's answer
            self._update()

    def _update(self) -> None:
        members = frozenset(r for r, alive in self._seen.items() if alive)
        old = self.view.members
        if members == old and self.view.epoch:
            return
        self.view = View(members, self.view.epoch + 1)
        joined, left = members - old, old - members
        if self.view.epoch > 1:
            log.info("replica %s: view %s (epoch %d; joined %s, left %s)", self._replica_id,
                     sorted(members), self.view.epoch, sorted(joined), sorted(left))
        if self.on_change is not None:
            try:
                self.on_change(self.view, joined, left)
            except Exception:  # a listener's bug must not stop the view
                log.exception("membership on_change failed")
