"""The session store: every session's life, owned in one place.

Sessions are created here (their filter opened in the backend's worker thread), their
samples queued (:meth:`SessionStore.submit`) for the micro-batchers, and they are removed
here: deleted, evicted when idle, handed over to another replica, closed at shutdown. The
single consumer of a session's FIFO is its lock: its samples are applied one at a time, in
arrival order, whichever transport brought them. Memory per session is bounded
(``max_pending`` queued samples, the ring buffer, the filter's own bounded state); the number
of sessions is bounded (``max_sessions``) and idle sessions are evicted after
``idle_timeout_s``. The lookups and tenancy are :mod:`service.core.registry`; one session's
state is :mod:`service.core.session`; restoring from records is :mod:`service.core.restore`.

Every committed estimate goes, once, to the store's ``estimate_listeners`` (the Zenoh bridge,
the event hub of ``/sessions/{id}/events``); every removed session to its ``close_listeners``.
"""

from __future__ import annotations

import asyncio
import logging
import time
import uuid
from collections.abc import Callable

import numpy as np

from filters.base import Estimate
from plants.declaration import PlantClass
from service.core.backends import Backends
from service.core.batching import Job, MicroBatcher, Outcome
from service.core.errors import (
    BackloggedError,
    BatchTooLargeError,
    EvapError,
    InternalError,
    InvalidInputError,
    SessionExistsError,
    ShuttingDownError,
    TooManySessionsError,
)
from service.core.intake import Intake
from service.core.metrics import Metrics
from service.core.placement import LocalPlacement, Placement
from service.core.registry import Registry
from service.core.session import DEFAULT_WINDOW, Ring, Session
from service.core.tenancy import MAX_SESSION_ID, namespaced
from service.settings import Settings

log = logging.getLogger("evap.sessions")

class SessionStore(Registry):
    """Creation, sample submission, deletion, eviction and drain of sessions (the lookups:
    :class:`Registry`)."""

    def __init__(self, settings: Settings, backends: Backends, metrics: Metrics,
                 on_estimate: Callable[[Session, Estimate], None] | None = None):
        super().__init__(metrics)
        self.settings = settings
        self.backends = backends
        self.estimate_listeners: list[Callable[[Session, Estimate], None]] = (
            [on_estimate] if on_estimate is not None else [])
        self.close_listeners: list[Callable[[Session], None]] = []
        self._outside = {b.name: metrics.outside_support.labels(backend=b.name)
                         for b in backends.all()}
        # one batcher per (class, backend): a round never mixes classes
        self.batchers = {b.key: MicroBatcher(b, metrics, self._estimated)
                         for b in backends.all()}
        self._closing = False
        self.placement: Placement = LocalPlacement()  # who owns a session (SPEC 9)
        self.intake = Intake()  # the gate a drain closes
        self.restore_progress = {"total": 0, "restored": 0, "unavailable": 0, "failed": 0}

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

    # --- creation and lookup ------------------------------------------------------------
    def create(self, backend: str | None = None, params: dict | None = None,
               session_id: str | None = None, tenant: str | None = None,
               plant: str | None = None) -> Session:
        """Register a session of class ``plant`` (None: EVAP_DEFAULT_PLANT) now (so samples
        can queue on it) and open its filter in the background; ``await store.opened(session)``
        to know it is open. With ``tenant``, the id is ``<tenant>.<session_id or uuid4 hex>``."""
        if self._closing:
            raise ShuttingDownError("the service is shutting down")
        b = self.backends.get(backend, plant)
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
        s = Session(sid, b, p, Ring.of(b.n_ctx or DEFAULT_WINDOW, b.plant))
        self.add(s)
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
        self.batchers[s.backend.key].notify(s)

    def get_or_create(self, sid: str, plant: str | None = None, backend: str | None = None,
                      U: np.ndarray | None = None, Y: np.ndarray | None = None) -> Session:
        """The session ``sid``; if unknown, created with ``plant`` and ``backend`` (None: the
        defaults), as a Zenoh sample may carry them, unless the samples ``U``, ``Y`` that
        would be its first are not of that class's lengths (:class:`InvalidInputError`: no
        session is created)."""
        s = self._sessions.get(sid)
        if s is not None:
            return s
        if U is not None:
            check_lengths(self.backends.get(backend, plant).plant, sid, U, Y)
        return self.create(backend, session_id=sid, plant=plant)

    # --- samples ------------------------------------------------------------------------
    def submit(self, s: Session, U: np.ndarray, Y: np.ndarray, transport: str,
               outcome: Outcome | None = None) -> Job:
        """Queue samples ``U`` (n, nu), ``Y`` (n, ny) of the session's class on ``s`` in
        arrival order; returns the job, whose ``future`` is ``outcome`` or, by default, a new
        asyncio future to await."""
        if s.closed:
            raise s.closed_error()
        check_lengths(s.backend.plant, s.id, U, Y)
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
        self.batchers[s.backend.key].notify(s)
        return job

    @property
    def restoring(self) -> int:
        """Sessions still to be restored."""
        p = self.restore_progress
        return p["total"] - p["restored"] - p["unavailable"] - p["failed"]

    # --- drain (stop) ------------------------------------------------------------------
    @property
    def closing(self) -> bool:
        return self._closing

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
        batcher = self.batchers.get(s.backend.key)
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


def check_lengths(pc: PlantClass, sid: str, U: np.ndarray, Y: np.ndarray) -> None:
    """:class:`InvalidInputError` naming the lengths unless every sample's ``u`` and ``y``
    have those of class ``pc``, session ``sid``'s."""
    for key, a, want, names in (("u", U, pc.nu, pc.inputs), ("y", Y, pc.ny, pc.outputs)):
        if a.shape[1:] != (want,):
            got = a.shape[1] if a.ndim == 2 else "varying numbers of"
            listed = ", ".join(f"{v.name} [{v.unit}]" if v.unit else v.name for v in names)
            raise InvalidInputError(f"{key}: {got} values per sample; session {sid!r} is of "
                                    f"the plant class {pc.name!r}, whose {key} has {want} "
                                    f"({listed})")


def check_tags(s: Session, plant: str | None, backend: str | None) -> None:
    """:class:`InvalidInputError` if a sample names a class or backend that is not its
    session's (they choose what a Zenoh sample creates; they never change a session)."""
    for what, named, own in (("plant", plant, s.backend.plant.name),
                             ("backend", backend, s.backend.name)):
        if named is not None and named != own:
            raise InvalidInputError(f"{what}: the sample names {named!r}, session {s.id!r} "
                                    f"is of the {what} {own!r}")


def _retrieve(fut: asyncio.Future) -> None:
    """Done-callback: consume a background future's exception (logged, never lost)."""
    if not fut.cancelled() and fut.exception() is not None:
        exc = fut.exception()
        if not isinstance(exc, EvapError):
            log.error("background task failed: %r", exc)
