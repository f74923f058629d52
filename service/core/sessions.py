"""The session store: every session's state, owned in one place.

A session holds its backend and parameters, its filter (opened in the backend's worker
thread), the FIFO of queued sample jobs, the sample counter ``k`` (index of the last applied
sample, -1 before the first), the last estimate, a ring buffer of the last ``n_ctx`` samples
with their estimates (what the dashboard plots), its sample rate, the count of its samples
outside the model's input support (``meta_filter``), and its creation and last-seen times.
Only the event loop touches a :class:`Session`; only the backend's single worker thread touches
its filter. That single consumer of the per-session
FIFO is the session's lock: its samples are applied one at a time, in arrival order, whichever
transport brought them. Memory per session is bounded (``max_pending`` queued samples, the
ring buffer, the filter's own bounded state); the number of sessions is bounded
(``max_sessions``) and idle sessions are evicted after ``idle_timeout_s``.

Tenancy (SPEC 7) is enforced here, once, in the lookups: a lookup with a ``scope`` (a tenant)
finds only that tenant's sessions, ids ``<tenant>.<name>`` (:mod:`service.core.tenancy`),
and answers any other id exactly as an unknown one; ``create`` with a tenant names the
session in its namespace, and lookups name it the same way (``<name>`` alone is
``<tenant>.<name>``).

Every committed estimate goes, once, to the store's ``estimate_listeners`` (the Zenoh bridge,
the event hub of ``/sessions/{id}/events``); every removed session to its ``close_listeners``.
"""

from __future__ import annotations

import asyncio
import logging
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from filters.base import Estimate
from service.core.backends import Backend, Backends
from service.core.batching import Job, MicroBatcher, Outcome, SampleQueue
from service.core.errors import (
    BackloggedError,
    BatchTooLargeError,
    EvapError,
    InternalError,
    InvalidInputError,
    SessionExistsError,
    ShuttingDownError,
    TooManySessionsError,
    UnknownSessionError,
)
from service.core.metrics import Metrics
from service.core.placement import LocalPlacement, Placement
from service.core.record import SessionRecord
from service.core.tenancy import MAX_SESSION_ID, in_scope, namespaced
from service.settings import Settings

log = logging.getLogger("evap.sessions")

DEFAULT_WINDOW = 500  # ring-buffer length for backends without a context length
RATE_WINDOW_S = 10  # the sample rate is measured over the last 10 s


class Ring:
    """The last ``n`` samples and their estimates in a preallocated (n, 8) array, one row
    ``(u1, u2, y, x1, x2, std1, std2, in_support)``; ``in_support`` is 1, 0 or NaN (the
    backend does not say). 32 KB per session at n = 500."""

    COLUMNS = 8

    def __init__(self, n: int):
        self._a = np.zeros((n, self.COLUMNS))
        self._count = 0

    def push(self, u: np.ndarray, y: np.ndarray, est: Estimate) -> None:
        row = self._a[self._count % len(self._a)]
        row[:2], row[2], row[3:5], row[5:7] = u, y[0], est.x_hat, est.x_std
        row[7] = np.nan if est.in_support is None else float(est.in_support)
        self._count += 1

    def __len__(self) -> int:
        return min(self._count, len(self._a))

    def array(self) -> np.ndarray:
        """(len, 8) copy, oldest first."""
        n, i = len(self._a), self._count % len(self._a)
        if self._count < n:
            return self._a[:self._count].copy()
        return np.concatenate((self._a[i:], self._a[:i]))  # (np.roll: the same, 2x slower)

    def last(self) -> np.ndarray:
        """The newest row (8,) (a view); only when ``len(self) > 0``."""
        return self._a[(self._count - 1) % len(self._a)]

    @classmethod
    def from_array(cls, n: int, rows: np.ndarray) -> Ring:
        """A ring of length n holding ``rows`` (m, 8), oldest first (its latest n if m > n)."""
        ring = cls(n)
        rows = rows[-n:]
        ring._a[:len(rows)] = rows
        ring._count = len(rows)
        return ring


class RateMeter:
    """Samples per second over the last ``window_s`` seconds, from the samples' arrival times.

    One counter per whole second in a ring (bounded state, O(1) per sample): the rate is the
    count of the last ``window_s`` seconds (the current one partly elapsed) over the time they
    cover, or over the time since the first sample when that is shorter (at least 1 s, so a
    first burst does not read as an absurd rate).
    """

    def __init__(self, window_s: int = RATE_WINDOW_S):
        self._counts = [0] * window_s
        self._second: int | None = None  # the whole second the newest counter holds
        self._first: float | None = None  # arrival time of the first sample

    def _advance(self, second: int) -> None:
        if self._second is None:
            self._second = second
            return
        w = len(self._counts)
        for s in range(self._second + 1, min(second, self._second + w) + 1):
            self._counts[s % w] = 0  # seconds without samples since the newest counter
        self._second = max(self._second, second)

    def add(self, t: float, n: int = 1) -> None:
        if self._first is None:
            self._first = t
        second = int(t)
        self._advance(second)
        if second > self._second - len(self._counts):  # not older than the window
            self._counts[second % len(self._counts)] += n

    def rate(self, now: float) -> float:
        if self._first is None:
            return 0.0
        self._advance(int(now))
        covered = len(self._counts) - 1 + (now - int(now))
        return sum(self._counts) / max(1.0, min(covered, now - self._first))


@dataclass(eq=False)
class Session:
    id: str
    backend: Backend
    params: np.ndarray | None
    window: Ring
    created_at: float = field(default_factory=time.time)
    last_seen_at: float = field(default_factory=time.time)
    last_seen: float = field(default_factory=time.monotonic)
    filter: Any = None  # set once opened in the backend's worker thread
    k: int = -1
    last: Estimate | None = None
    n_outside_support: int = 0  # samples whose input lay outside the model's input support
    rate: RateMeter = field(default_factory=RateMeter)
    queue: SampleQueue = field(default_factory=SampleQueue)  # its jobs, pending, busy
    closed: str | None = None  # why it was closed, once closed
    open_task: asyncio.Task | None = None
    version: int = 0  # commits so far in this process: a snapshot is due when it changed
    restored: dict | None = None  # restored from a snapshot: at_k, snapshot_at, clean, ...
    notice_due: bool = False  # after a crash: say so on evap/<id>/error before the next one
    # The router's stamp (ntp64, router id) of the last Zenoh sample applied, when replicated:
    # a replica taking the session over applies only the samples stamped after it.
    stamp: tuple[int, str] | None = None
    handed_over: bool = False  # removed because another replica owns it now (record kept)
    released: bool = False  # its next snapshot hands it over (the record says so)

    @property
    def pending(self) -> int:
        return self.queue.pending

    def commit(self, est: Estimate, u: np.ndarray, y: np.ndarray) -> None:
        self.k, self.last = est.k, est
        self.window.push(u, y, est)
        self.version += 1
        if est.in_support is False:
            self.n_outside_support += 1

    def closed_error(self) -> EvapError:
        return UnknownSessionError(f"session {self.id!r} was {self.closed}")

    def record(self, now: float) -> SessionRecord:
        """Event loop, while no round holds the session: its state as plain data (copies of
        what changes; estimates are never changed once made)."""
        model = self.backend.model_of(self.filter)
        last = None if self.last is None else {
            "k": self.last.k, "x_hat": self.last.x_hat, "x_std": self.last.x_std,
            "in_support": self.last.in_support}
        return SessionRecord(
            session_id=self.id, backend=self.backend.name, k=self.k, params=self.params,
            created_at=self.created_at, last_seen_at=self.last_seen_at,
            n_outside_support=self.n_outside_support, last=last, ring=self.window.array(),
            filter=self.backend.snapshot(self.filter), snapshot_at=now,
            model_digest=None if model is None else model["digest"],
            # the owner, as service.core.tenancy reads it off the id (its first chunk)
            tenant=self.id.partition(".")[0] if "." in self.id else None,
            extra={**({} if self.stamp is None else {"stamp": list(self.stamp)}),
                   **({"released": True} if self.released else {})})


class DrainingError(ShuttingDownError):
    """The service is draining (SIGTERM): no new samples or sessions; come back after
    ``Retry-After`` seconds (here, or at another replica)."""

    def __init__(self, detail: str, retry_after_s: int):
        super().__init__(detail)
        self.headers = {"Retry-After": str(retry_after_s)}


class SessionStore:
    """Creation, lookup, sample submission, deletion and eviction of sessions."""

    def __init__(self, settings: Settings, backends: Backends, metrics: Metrics,
                 on_estimate: Callable[[Session, Estimate], None] | None = None):
        self.settings = settings
        self.backends = backends
        self.metrics = metrics
        self._sessions: dict[str, Session] = {}
        self.estimate_listeners: list[Callable[[Session, Estimate], None]] = (
            [on_estimate] if on_estimate is not None else [])
        self.close_listeners: list[Callable[[Session], None]] = []
        self._outside = {b.name: metrics.outside_support.labels(backend=b.name)
                         for b in backends.all()}
        self.batchers = {b.name: MicroBatcher(b, metrics, self._estimated)
                         for b in backends.all()}
        self._closing = False
        self.placement: Placement = LocalPlacement()  # who owns a session (SPEC 9)
        self._retry_after: int | None = None  # set while draining
        self.restore_progress = {"total": 0, "restored": 0, "unavailable": 0, "failed": 0}

    def __len__(self) -> int:
        return len(self._sessions)

    def values(self) -> list[Session]:
        return list(self._sessions.values())

    def ids(self, scope: str | None = None) -> list[str]:
        return [sid for sid in self._sessions if in_scope(sid, scope)]

    def count(self, scope: str | None = None) -> int:
        return len(self._sessions) if scope is None else len(self.ids(scope))

    def start(self) -> None:
        for b in self.batchers.values():
            b.start()

    def _estimated(self, s: Session, est: Estimate) -> None:
        """Event loop: ``est`` has just been committed to ``s``; count it, fan it out once."""
        if est.in_support is False:
            self._outside[s.backend.name].inc()
        for listener in self.estimate_listeners:
            try:
                listener(s, est)
            except Exception:  # one listener's failure must not stop the others or the round
                log.exception("estimate listener %r failed", listener)

    def page(self, offset: int, limit: int, query: str = "",
             scope: str | None = None) -> tuple[int, list[Session]]:
        """Sessions of ``scope`` in creation order whose id or backend contains ``query``
        (any case): their number and the ``limit`` of them from ``offset``."""
        q = query.lower()
        mine = self._sessions.values() if scope is None else \
            [s for s in self._sessions.values() if in_scope(s.id, scope)]
        matched = [s for s in mine if q in s.id.lower() or q in s.backend.name] if q \
            else list(mine)
        return len(matched), matched[offset:offset + limit]

    # --- creation and lookup ------------------------------------------------------------
    def create(self, backend: str | None = None, params: dict | None = None,
               session_id: str | None = None, tenant: str | None = None) -> Session:
        """Register a session now (so samples can queue on it) and open its filter in the
        background; ``await store.opened(session)`` to know it is open. With ``tenant``, the
        id is ``<tenant>.<session_id or uuid4 hex>``."""
        if self._closing:
            raise ShuttingDownError("the service is shutting down")
        b = self.backends.get(backend)
        p = b.check_params(params)
        sid = namespaced(tenant, session_id or uuid.uuid4().hex)
        if len(sid) > MAX_SESSION_ID:
            raise InvalidInputError(f"session_id: {sid!r} (with the tenant's prefix) is longer "
                                    f"than {MAX_SESSION_ID} characters")
        if sid in self._sessions:
            raise SessionExistsError(f"session {sid!r} already exists")
        if len(self._sessions) >= self.settings.max_sessions:
            self.evict_idle()
            if len(self._sessions) >= self.settings.max_sessions:
                raise TooManySessionsError(f"{self.settings.max_sessions} sessions are open (the "
                                      "maximum): delete one or wait for idle eviction")
        s = Session(sid, b, p, Ring(b.n_ctx or DEFAULT_WINDOW))
        self._sessions[sid] = s
        self.metrics.sessions.labels(backend=b.name).inc()
        s.open_task = asyncio.get_running_loop().create_task(self._open(s))
        s.open_task.add_done_callback(_retrieve)
        return s

    async def opened(self, s: Session) -> Session:
        """Wait until ``s``'s filter is open; raises the open error (the session is gone)."""
        await asyncio.shield(s.open_task)
        return s

    async def _open(self, s: Session) -> None:
        loop = asyncio.get_running_loop()
        try:
            f = await loop.run_in_executor(s.backend.executor, s.backend.open, s.params)
        except Exception as exc:
            err = exc if isinstance(exc, EvapError) else InternalError(
                f"cannot open a {s.backend.name} filter: {type(exc).__name__}: {exc}")
            self._remove(s, f"not opened: {err.detail}", err)
            raise err from None
        if s.closed:  # deleted while opening
            loop.run_in_executor(s.backend.executor, s.backend.close, f)
            raise s.closed_error()
        s.filter = f
        self.batchers[s.backend.name].notify(s)

    def get(self, sid: str, scope: str | None = None) -> Session:
        """The session ``sid`` of ``scope``; unknown, or another tenant's: the same 404 with
        the same body. A tenant may name its sessions with or without its prefix, as
        ``create`` takes them (``line-3`` is ``<tenant>.line-3``)."""
        s = self.find(sid, scope)
        if s is None:
            raise UnknownSessionError(f"no session {sid!r}")
        return s

    def find(self, sid: str, scope: str | None = None) -> Session | None:
        # namespaced() keeps an id already in the scope's namespace and prefixes any other,
        # so another tenant's id can only ever name a session of the caller's own
        return self._sessions.get(sid if scope is None else namespaced(scope, sid))

    def get_or_create(self, sid: str) -> Session:
        """The session ``sid``, created with the default backend if unknown (Zenoh path)."""
        s = self._sessions.get(sid)
        return s if s is not None else self.create(session_id=sid)

    # --- samples ------------------------------------------------------------------------
    def submit(self, s: Session, U: np.ndarray, Y: np.ndarray, transport: str,
               outcome: Outcome | None = None) -> Job:
        """Queue samples ``U`` (n, 2), ``Y`` (n, 1) on ``s`` in arrival order; returns the job,
        whose ``future`` is ``outcome`` or, by default, a new asyncio future to await."""
        if s.closed:
            raise s.closed_error()
        n = len(U)
        if n > self.settings.max_batch_samples:
            raise BatchTooLargeError(f"{n} samples in one request; at most "
                                f"{self.settings.max_batch_samples} (EVAP_MAX_BATCH_SAMPLES)")
        if s.pending + n > self.settings.max_pending:
            raise BackloggedError(f"session {s.id!r} has {s.pending} samples queued; at most "
                             f"{self.settings.max_pending} (EVAP_MAX_PENDING)")
        job = Job(s, U, Y, transport,
                  outcome if outcome is not None else asyncio.get_running_loop().create_future())
        s.queue.push(job)
        s.last_seen, s.last_seen_at = job.arrived, time.time()
        s.rate.add(job.arrived, n)
        # Even an inline backend steps in the batcher's next round, not here: the samples of
        # other sessions that arrive meanwhile share it (a Zenoh burst, concurrent POSTs),
        # which measured 1.3-1.5x the EKF's throughput of stepping each request at once.
        self.batchers[s.backend.name].notify(s)
        return job

    # --- restore (start) ----------------------------------------------------------------
    def check_records(self, records: list[SessionRecord]) -> list[str]:
        """Why records cannot be restored here (empty: all can). Records of a backend that is
        not running (the meta-filter without its model) are not a problem: they wait in the
        store (see :meth:`restore`)."""
        problems = []
        if len(records) > self.settings.max_sessions:
            problems.append(f"{len(records)} sessions, more than EVAP_MAX_SESSIONS="
                            f"{self.settings.max_sessions}")
        for rec in records:
            b = self.backends.find(rec.backend)
            if b is None:
                continue
            try:
                b.check_params(b.params_dict(rec.params))
                b.check_state(rec.filter)
            except (EvapError, ValueError, KeyError, TypeError) as exc:
                problems.append(f"session {rec.session_id!r} ({rec.backend}): "
                                f"{getattr(exc, 'detail', exc)}")
        return problems

    async def restore(self, records: list[SessionRecord], clean: bool,
                      chunk: int = 64) -> None:
        """Bring the sessions of ``records`` back: all registered at once (samples that
        arrive meanwhile queue behind the restored state, in order; no id is re-created),
        then their filters restored in the backends' worker threads, ``chunk`` at a time.
        ``restore_progress`` counts them for /readyz. ``clean``: the previous process
        stopped cleanly; otherwise each session announces, once, that it was restored."""
        loop = asyncio.get_running_loop()
        p = self.restore_progress
        p.update(total=len(records), restored=0, unavailable=0, failed=0)
        todo: dict[str, list[tuple[Session, SessionRecord]]] = {}
        for rec in records:
            b = self.backends.find(rec.backend)
            if b is None:  # kept in the store, untouched, for a start with that backend
                p["unavailable"] += 1
                log.warning("session %r not restored: backend %s is unavailable", rec.session_id,
                            rec.backend)
                continue
            s = Session(rec.session_id, b, rec.params,
                        Ring.from_array(b.n_ctx or DEFAULT_WINDOW, rec.ring),
                        created_at=rec.created_at, last_seen_at=rec.last_seen_at, k=rec.k,
                        n_outside_support=rec.n_outside_support)
            stamp = rec.extra.get("stamp") if isinstance(rec.extra, dict) else None
            if isinstance(stamp, list) and len(stamp) == 2:
                s.stamp = (int(stamp[0]), str(stamp[1]))
            if rec.last is not None:
                s.last = Estimate(int(rec.last["k"]), rec.last["x_hat"], rec.last["x_std"],
                                  rec.last["in_support"])
            s.restored = {"at_k": rec.k, "snapshot_at": rec.snapshot_at,
                          "restored_at": time.time(), "clean": clean}
            s.notice_due = not clean
            s.open_task = loop.create_future()
            self._sessions[s.id] = s
            self.metrics.sessions.labels(backend=b.name).inc()
            todo.setdefault(b.name, []).append((s, rec))
        for name, pairs in todo.items():
            b = self.backends.get(name)
            for c in range(0, len(pairs), chunk):
                part = pairs[c:c + chunk]
                filters = await loop.run_in_executor(
                    b.executor, b.restore_many, [rec.params for _, rec in part],
                    [rec.filter for _, rec in part])
                for (s, _), f in zip(part, filters, strict=True):
                    self._restored(s, f)

    def _restored(self, s: Session, f) -> None:
        p = self.restore_progress
        s.open_task.set_result(None)
        if isinstance(f, BaseException):
            # Not removed through _remove: its record stays in the store, untouched.
            p["failed"] += 1
            log.error("session %r not restored: %s", s.id, f)
            if self._sessions.get(s.id) is s:
                del self._sessions[s.id]
                self.metrics.sessions.labels(backend=s.backend.name).dec()
            s.closed = f"not restored: {f}"
            s.queue.fail_all(InternalError(f"session {s.id!r} could not be restored: {f}"))
            return
        p["restored"] += 1
        if s.closed:  # deleted while it was being restored
            s.backend.executor.submit(s.backend.close, f)
            return
        s.filter = f
        self.batchers[s.backend.name].notify(s)

    @property
    def restoring(self) -> int:
        """Sessions still to be restored."""
        p = self.restore_progress
        return p["total"] - p["restored"] - p["unavailable"] - p["failed"]

    # --- drain (stop) ------------------------------------------------------------------
    @property
    def closing(self) -> bool:
        return self._closing

    def stop_intake(self, retry_after_s: int) -> None:
        """From now on :meth:`check_intake` refuses: REST sample posts and session creation
        answer 503 with ``Retry-After`` (what is queued is still applied)."""
        self._retry_after = max(1, int(retry_after_s))

    def check_intake(self) -> None:
        """The one check of every intake path that a drain closes (the REST routes and the
        ASGI fast path call it): raises :class:`DrainingError` while draining."""
        if self._retry_after is not None:
            raise DrainingError("the service is draining before it stops: samples and new "
                                f"sessions are refused; retry in {self._retry_after} s",
                                self._retry_after)

    def idle(self) -> bool:
        """No sample queued or in a round, on any session (every answer committed)."""
        return all(s.queue.idle for s in self._sessions.values()) and \
            all(b.idle for b in self.batchers.values())

    async def quiesce(self, timeout_s: float) -> bool:
        """Wait until :meth:`idle` (True) or ``timeout_s`` passed (False)."""
        deadline = time.monotonic() + timeout_s
        while not self.idle():
            if time.monotonic() >= deadline:
                return False
            await asyncio.sleep(0.005)
        return True

    # --- deletion and eviction ----------------------------------------------------------
    def delete(self, sid: str, scope: str | None = None) -> None:
        self._remove(self.get(sid, scope), "deleted")

    def hand_over(self, s: Session, to: str) -> None:
        """Let ``s`` go to the replica ``to`` (it owns it now): closed here, its record kept
        in the state store for its new owner; queued samples fail as after a shutdown."""
        s.handed_over = True
        self._remove(s, f"handed over to replica {to}",
                     ShuttingDownError(f"session {s.id!r} moved to replica {to}: retry"))

    def _remove(self, s: Session, why: str, err: EvapError | None = None) -> None:
        if s.closed:
            return
        s.closed = why
        if self._sessions.get(s.id) is s:
            del self._sessions[s.id]
        self.metrics.sessions.labels(backend=s.backend.name).dec()
        batcher = self.batchers.get(s.backend.name)
        if batcher is not None:
            batcher.discard(s)
        s.queue.fail_all(err or s.closed_error())
        if s.filter is not None:
            f, s.filter = s.filter, None
            fut = asyncio.get_running_loop().run_in_executor(s.backend.executor,
                                                            s.backend.close, f)
            fut.add_done_callback(_retrieve)
        for listener in self.close_listeners:
            try:
                listener(s)
            except Exception:
                log.exception("close listener %r failed", listener)

    def evict_idle(self, now: float | None = None) -> int:
        """Close the sessions without queued samples idle for ``idle_timeout_s``."""
        now = time.monotonic() if now is None else now
        idle = [s for s in self._sessions.values()
                if now - s.last_seen > self.settings.idle_timeout_s and s.queue.idle
                and s.filter is not None]
        for s in idle:
            self._remove(s, f"evicted after {self.settings.idle_timeout_s:g} s idle")
        if idle:
            self.metrics.evicted.inc(len(idle))
            log.info("evicted %d idle sessions", len(idle))
        return len(idle)

    async def close(self) -> None:
        """Shutdown: refuse new work, fail queued jobs, stop the batchers, close filters."""
        self._closing = True
        for b in self.batchers.values():
            await b.stop()
        for s in list(self._sessions.values()):
            self._remove(s, "closed: the service shut down",
                         ShuttingDownError("the service shut down"))


def _retrieve(fut: asyncio.Future) -> None:
    """Done-callback: consume a background future's exception (logged, never lost)."""
    if not fut.cancelled() and fut.exception() is not None:
        exc = fut.exception()
        if not isinstance(exc, EvapError):
            log.error("background task failed: %r", exc)
