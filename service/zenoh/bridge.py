"""The Zenoh side of the service: samples in on ``evap/*/samples``, estimates out.

- Subscribes to ``evap/*/samples``; a payload is JSON ``{"u": [...], "y": [...]}`` (or
  ``{"samples": [...]}``) of the session's class, parsed as strictly as the REST bodies. A
  sample for an unknown session creates it, of the class and backend the message names
  (``"plant"``, ``"backend"`` beside ``u`` and ``y``, or beside ``samples``) or the defaults.
- Publishes every estimate of every session (whichever transport brought the sample) on
  ``evap/<session_id>/x_hat`` as JSON ``{session_id, k, x_hat, x_std, backend, plant}``.
- A malformed or refused message, or one whose estimate is not finite, is a counted drop
  (``evap_zenoh_dropped_total{reason}``) and a JSON ``{session_id, error, detail}`` on
  ``evap/<session_id>/error``; it never changes the session.

Replicas (SPEC 9, ``EVAP_REPLICA_ID``): with a :class:`~service.core.placement.Placement` set, the
Zenoh thread reads the session id off the key and, before decoding anything, keeps a sample
of a session this replica does not own in the bounded ring of foreign samples
(``evap_zenoh_foreign_total``) with the router's stamp; so does the loop for a session being
taken over (:class:`Routing`, the cluster's). A sample the Zenoh thread accepted while its session
was ours is applied while the session is open here and not released, even if the view has
changed since (the release drains the inbox first: :meth:`ZenohBridge.drain_inbox`). A
replica taking a session over replays from the ring the samples stamped after the snapshot it
loaded (:mod:`service.cluster.ring`). Estimates then carry ``replica`` and ``epoch``.

The subscriber callback runs on a Zenoh thread: it copies the key and payload into a bounded
inbox and, once per burst, wakes the event loop with ``loop.call_soon_threadsafe``; it never
blocks and never calls Zenoh. The loop drains the inbox in arrival order.
Publications go through :mod:`service.zenoh.publisher`: a bounded queue, one publisher thread,
a declared publisher per key with blocking congestion control, so neither the event loop nor
a Zenoh callback ever waits on the network and no estimate is dropped silently: one that
cannot be queued, like a sample message the inbox has no room for, is counted and reported
on ``evap/<id>/error``.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import logging
import time
from typing import TYPE_CHECKING, Protocol

import zenoh

from filters.base import Estimate
from service.core.batching import Reported
from service.core.errors import (
    BodyTooLargeError,
    EvapError,
    UnknownSessionError,
)
from service.core.placement import Placement
from service.core.sessions import check_tags
from service.settings import Settings
from service.wire.codec import parse_samples
from service.zenoh.config import service_config
from service.zenoh.publisher import Publications

if TYPE_CHECKING:
    from service.core.metrics import Metrics
    from service.core.session import Session
    from service.core.sessions import SessionStore

log = logging.getLogger("evap.zenoh")

SAMPLES_KEY = "evap/*/samples"
DRAIN_MAX = 1024  # messages handled per event-loop callback
LEND_EVERY_S = 0.001  # the publisher thread is lent the loop's time at most this often


Stamp = tuple[int, str]  # the router's hybrid-logical-clock time (ntp64) and its id


def stamp_of(sample: zenoh.Sample) -> Stamp | None:
    ts = sample.timestamp
    # str() of the NTP64 is its raw 64-bit value (seconds << 32 | fraction, the HLC's
    # counter in the low bits); as_nanos() would round stamps of one nanosecond together
    return None if ts is None else (int(str(ts.get_time_as_ntp64())), str(ts.get_id()))


class Stamped(Reported):
    """A Zenoh job's outcome that, once every sample of it is applied, records its stamp on
    the session (in the same loop step as the commits, so a snapshot sees both together)."""

    __slots__ = ("_session", "_stamp")

    def __init__(self, on_error, session: Session, stamp: Stamp):
        super().__init__(on_error)
        self._session, self._stamp = session, stamp

    def set_result(self, result) -> None:
        self._done = True
        self._session.stamp = self._stamp


def restored_detail(s: Session) -> str:
    r = s.restored
    if "detail" in r:  # a replica's take-over says what it replayed
        return r["detail"]
    when = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(r["snapshot_at"]))
    return (f"the service stopped without a final snapshot; this session was restored as of "
            f"k={r['at_k']} (its snapshot of {when}): samples sent after k={r['at_k']} and "
            "before the restart were lost; resend them")


class Routing(Protocol):
    """A replica's say over the samples received (:class:`service.cluster.ring.SampleRouting`
    is one); one process has none: every session is local."""

    placement: Placement  # who owns a session; read from the Zenoh thread

    def keep(self, sid: str, stamp: Stamp | None, payload: bytes,
             foreign: bool = True) -> None: ...  # any thread: not applied here now

    def holds_back(self, sid: str, open_here: bool) -> bool: ...  # loop: wait for a take-over


class ZenohBridge:
    """One Zenoh session of the service: the subscriber, the publisher thread."""

    def __init__(self, settings: Settings, metrics: Metrics):
        self.settings = settings
        self.metrics = metrics
        self.session: zenoh.Session | None = None
        self.error: str | None = "not started"
        self.publications: Publications | None = None
        self._sub = None
        self._store: SessionStore | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._inbox: collections.deque[tuple[str, bytes | int, Stamp | None]] = collections.deque()
        self.routing: Routing | None = None  # replicas only (None: every session local)
        self._drain_due = False
        self._lend_due = False  # a lend to the publisher thread is scheduled
        self._last_lend = float("-inf")  # when the last one ran (loop time)

    @property
    def up(self) -> bool:
        return self.session is not None and self.error is None

    async def start(self, store: SessionStore, session: zenoh.Session | None = None,
                    routing: Routing | None = None) -> None:
        """Open the Zenoh session (or use ``session`` and ``routing``, a replica's, from the
        cluster) and subscribe; on failure log it and stay down (HTTP runs)."""
        self._store, self._loop, self.routing = store, asyncio.get_running_loop(), routing
        if session is not None:
            self.session = session
        else:
            conf = service_config(self.settings)  # the app checked the users file before
            try:
                self.session = await asyncio.to_thread(zenoh.open, conf)
            except Exception as exc:  # e.g. the listen port is taken: say so in /readyz
                self.error = f"cannot open Zenoh session: {exc}"
                log.error("%s", self.error)
                return
        self.publications = Publications(self.session, self.metrics, self.settings.zenoh_queue)
        self.publications.start()
        self._sub = self.session.declare_subscriber(SAMPLES_KEY, self._on_sample)
        self.error = None
        log.info("Zenoh %s listening on %s, connecting to %s, multicast %s, users %s",
                 self.settings.zenoh_mode, self.settings.listen_endpoints,
                 self.settings.connect_endpoints, self.settings.zenoh_multicast,
                 self.settings.zenoh_users or "none (no authentication, no access control)")

    async def stop_intake(self) -> None:
        """Drain: undeclare the sample subscriber (no new messages), then hand what the inbox
        holds to the store (those samples are applied like the rest of the queue)."""
        if self._sub is not None:
            sub, self._sub = self._sub, None
            await asyncio.to_thread(sub.undeclare)
        while self._inbox:
            self._drain()
            await asyncio.sleep(0)

    async def flush(self, timeout_s: float) -> bool:
        """Wait until every queued publication has left (``timeout_s`` at most)."""
        if self.publications is None:
            return True
        return await asyncio.to_thread(self.publications.flush, timeout_s)

    async def close(self) -> None:
        """Undeclare the subscriber, flush the publisher thread, close the session."""
        if self.session is None:
            return
        if self._sub is not None:
            await asyncio.to_thread(self._sub.undeclare)
        await asyncio.to_thread(self.publications.close)
        await asyncio.to_thread(self.session.close)
        self.session, self.error = None, "closed"

    # --- Zenoh thread -------------------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Copy the message into the inbox; wake the loop only if it is not already due to
        drain it (one wake-up per burst, not per message). A replica keeps a foreign
        session's sample in the ring instead, by its key, before decoding anything."""
        key = str(sample.key_expr)  # "evap/<id>/samples"
        routing = self.routing
        # An oversized payload is never copied: its size alone goes to the loop, which
        # reports it (a replica leaves another's to its owner).
        size = len(sample.payload)
        oversized = size > self.settings.max_body_bytes
        if routing is not None:
            sid = key.split("/")[1]
            if not routing.placement.is_local(sid):  # a view is replaced whole: thread-safe
                if not oversized:
                    routing.keep(sid, stamp_of(sample), sample.payload.to_bytes())
                return
        if len(self._inbox) >= self.settings.zenoh_queue:  # bounded, even if the loop stalls
            self.publications.lost(key.split("/")[1], "inbox_full")  # counted and reported
            return
        self._inbox.append((key, size if oversized else sample.payload.to_bytes(),
                            stamp_of(sample) if routing is not None else None))
        if not self._drain_due:
            self._drain_due = True
            # RuntimeError: the loop is closed, the service is shutting down.
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._drain)

    # --- event loop ---------------------------------------------------------------------
    def _drain(self) -> None:
        self._drain_due = False  # before draining: a message appended from now on re-arms it
        n = 0
        try:
            while n < DRAIN_MAX and self._inbox:
                n += 1
                self._handle(*self._inbox.popleft())
        finally:
            # One increment per drain, not per message: under an EKF burst py-spy found a
            # quarter of the loop's samples in counter increments (each takes a lock).
            self.metrics.zenoh_received.inc(n)
        if self._inbox and not self._drain_due:  # more left: let other work run, then go on
            self._drain_due = True
            self._loop.call_soon(self._drain)

    def drain_inbox(self) -> None:
        """Event loop: handle every message the inbox holds now (a release calls it, so that
        the samples that arrived while the session was ours are applied before its last
        snapshot)."""
        while self._inbox:
            self._drain()

    def _handle(self, key: str, payload: bytes | int, stamp: Stamp | None = None) -> None:
        sid = key.split("/")[1]  # "evap/<id>/samples": '*' matches exactly one chunk
        if isinstance(payload, int):  # its size: over the limit, never copied
            self._drop(sid, BodyTooLargeError(
                f"a samples payload of {payload} bytes is larger than EVAP_MAX_BODY_BYTES="
                f"{self.settings.max_body_bytes}: publish fewer samples per message"))
            return
        r = self.routing
        if r is not None:
            if not r.placement.is_local(sid):
                # The view changed while it waited in the inbox: it arrived while the session
                # was ours, and the new owner may not have it (it may have come before the
                # joiner's subscriber existed: service.cluster.membership), so it is applied
                # here while the session is open and not yet released; after that it is kept.
                s = self._store.find(sid)
                if s is None or s.closed or s.released:
                    r.keep(sid, stamp, payload)
                    return
            elif r.holds_back(sid, self._store.find(sid) is not None):
                r.keep(sid, stamp, payload, foreign=False)  # being taken over
                return
        self.apply(sid, payload, stamp)

    def apply(self, sid: str, payload: bytes, stamp: Stamp | None) -> None:
        """Event loop: decode a samples payload of ``sid`` and queue it (a replica's replay of
        its ring calls this too); a bad one is a counted drop and an error message."""
        try:
            got = parse_samples(payload, self.settings.max_batch_samples)
            s = self._store.get_or_create(sid, got.plant, got.backend, got.U, got.Y)
            check_tags(s, got.plant, got.backend)
            # Nobody awaits a Zenoh job: a failure is reported as it happens.
            failed = functools.partial(self._failed, sid)
            self._store.submit(s, got.U, got.Y, "zenoh",
                               Reported(failed) if stamp is None else Stamped(failed, s, stamp),
                               t=got.t)
        except EvapError as err:
            self._drop(sid, err)

    def _failed(self, sid: str, exc: BaseException) -> None:
        self._drop(sid, exc if isinstance(exc, EvapError) else EvapError(str(exc)))

    def _drop(self, sid: str, err: EvapError) -> None:
        self.metrics.zenoh_dropped.labels(reason=err.kind).inc()
        self.metrics.errors.labels(kind=err.kind, transport="zenoh").inc()
        if self.publications is not None:
            self.publications.error(sid, self._open_session(sid), err.kind, err.detail)

    def _open_session(self, sid: str) -> Session | None:
        try:
            return self._store.get(sid)
        except UnknownSessionError:
            return None

    def publish_estimate(self, s: Session, est: Estimate) -> None:
        """Event loop: queue ``est`` of ``s`` for ``evap/<id>/x_hat``; once the loop has
        finished what it is doing (a round's estimates), lend the publisher thread its time."""
        if self.publications is not None and self.session is not None:
            if s.notice_due:  # restored after a crash: say so once, before its next estimate
                s.notice_due = False
                self.publications.error(s.id, s, "restored", restored_detail(s),
                                        k=s.restored["at_k"])
            p = None if self.routing is None else self.routing.placement
            self.publications.estimate(
                s, est, None if p is None else {"replica": p.replica_id, "epoch": p.epoch})
            if not self._lend_due:
                self._lend_due = True
                # At most one lend per LEND_EVERY_S: under HTTP load every request's round
                # has one estimate, and waking the thread once per round cost 15 % of the
                # loop's samples (py-spy); a lone estimate, or a burst's rounds, are lent at once.
                wait = self._last_lend + LEND_EVERY_S - self._loop.time()
                if wait > 0:
                    self._loop.call_later(wait, self._lend)
                else:
                    self._loop.call_soon(self._lend)

    def _lend(self) -> None:
        self._lend_due = False
        self._last_lend = self._loop.time()
        if self.publications is not None:
            self.publications.lend()
