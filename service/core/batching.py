"""The micro-batcher: samples of many sessions, stepped together, each session in order.

Every request (an HTTP POST or a Zenoh message, one sample or a batch) becomes a :class:`Job`
queued on its session, in arrival order, on the event loop. One batcher per backend runs
*rounds*: it takes the sessions with queued samples (up to ``max_batch`` of them, longest
waiting first), up to ``per_session`` samples of each, and steps them in the backend's worker
thread as a sequence of ``step_many`` calls: call j steps the j-th taken sample of every
session that has one, so each call holds at most one sample per session and each session's
samples are applied one at a time in arrival order. For ``meta_filter`` one call is one
batched model evaluation. Before a round the batcher waits until the oldest queued sample is
``window_s`` old (or the round is full), so sessions whose samples arrive together share a call.

A sample whose step fails (non-finite estimate) leaves its filter unchanged and fails its job;
the job's later samples are not applied, other jobs go on.

This module owns the job type and a session's :class:`SampleQueue` (its FIFO of jobs and the
counters ``pending`` and ``busy``: written here and nowhere else); it knows a session only as
the :class:`Queued` protocol (what a round reads and writes of it), so :mod:`service.core.sessions`
imports it and not the other way. It imports no web or Zenoh layer.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import logging
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from filters.base import Estimate
from service.core.errors import (
    EvapError,
    InternalError,
    InvalidInputError,
    NonFiniteEstimateError,
    ShuttingDownError,
)

if TYPE_CHECKING:
    from service.core.backends import Backend
    from service.core.metrics import Metrics

log = logging.getLogger("evap.batching")


class SampleQueue:
    """One session's queued jobs, in arrival order, and its counters: ``pending`` (samples
    queued and not yet taken by a round; kept, not summed: O(1)) and ``busy`` (samples of it
    are in a round right now). The one place these are written."""

    __slots__ = ("_jobs", "pending", "busy")

    def __init__(self) -> None:
        self._jobs: deque[Job] = deque()
        self.pending = 0
        self.busy = False

    def __len__(self) -> int:
        return len(self._jobs)

    def __bool__(self) -> bool:
        return bool(self._jobs)

    @property
    def idle(self) -> bool:
        """Nothing queued and nothing in a round."""
        return not self._jobs and not self.busy

    def oldest_arrival(self) -> float:
        return self._jobs[0].arrived

    def push(self, job: Job) -> None:
        self._jobs.append(job)
        self.pending += job.n

    def take(self, at_most: int) -> list[tuple[Job, int]]:
        """Up to ``at_most`` samples, oldest first, for a round (marks the queue busy if any)."""
        samples: list[tuple[Job, int]] = []
        for job in self._jobs:
            while job.taken < job.n and len(samples) < at_most:
                samples.append((job, job.taken))
                job.taken += 1
            if len(samples) >= at_most:
                break
        while self._jobs and self._jobs[0].taken == self._jobs[0].n:
            self._jobs.popleft()
        self.pending -= len(samples)
        if samples:
            self.busy = True
        return samples

    def round_done(self) -> None:
        self.busy = False

    def drop(self, job: Job) -> None:
        """Forget ``job``'s samples not taken yet (a sample of it failed)."""
        if job in self._jobs:
            self._jobs.remove(job)
            self.pending -= job.n - job.taken

    def fail_all(self, err: EvapError) -> None:
        while self._jobs:
            self._jobs.popleft().fail(err)
        self.pending = 0


class Queued(Protocol):
    """A session as the batcher sees it (:class:`service.core.session.Session` is one): its
    queue, its filter (None until open), why it was closed."""

    filter: Any
    queue: SampleQueue
    closed: str | None
    k: int

    def commit(self, est: Estimate, u: np.ndarray, y: np.ndarray) -> None: ...

    def closed_error(self) -> EvapError: ...


class Outcome(Protocol):
    """Where a job's result goes: an :class:`asyncio.Future` (a caller that awaits it, HTTP)
    or a :class:`Reported` (a caller that only wants to hear of a failure, Zenoh)."""

    def done(self) -> bool: ...

    def set_result(self, result: list[Estimate]) -> None: ...

    def set_exception(self, exc: BaseException) -> None: ...


class Reported:
    """A job's outcome that nobody awaits: a failure is handed to ``on_error`` at once, a
    success is only marked done. Lighter than a future with a done callback, which the loop
    runs later as a callback of its own: under an EKF burst over Zenoh, resolving those
    futures took about a tenth of the event loop's samples (py-spy)."""

    __slots__ = ("_done", "_on_error")

    def __init__(self, on_error: Callable[[BaseException], None]):
        self._done = False
        self._on_error = on_error

    def done(self) -> bool:
        return self._done

    def set_result(self, result: list[Estimate]) -> None:
        self._done = True

    def set_exception(self, exc: BaseException) -> None:
        if not self._done:
            self._done = True
            try:
                self._on_error(exc)
            except Exception:  # a failed report must not stop the round that failed the job
                log.exception("reporting a failed job failed")


@dataclass(eq=False)
class Job:
    """The samples of one request, ``U`` (n, 2) and ``Y`` (n, 1); ``future`` resolves to the
    n estimates, or to the :class:`EvapError` of the first sample that failed."""

    session: Queued
    U: np.ndarray
    Y: np.ndarray
    transport: str
    future: Outcome
    arrived: float = field(default_factory=time.monotonic)
    taken: int = 0  # samples handed to a round so far
    estimates: list[Estimate] = field(default_factory=list)
    gaps: np.ndarray | None = None  # (n,) periods missed before each sample (source times)

    @property
    def n(self) -> int:
        return len(self.U)

    def fail(self, exc: EvapError) -> None:
        if not self.future.done():
            self.future.set_exception(exc)


Lane = tuple[Queued, Any, list[tuple[Job, int]]]  # (session, its filter, samples taken)


def _run_round(backend: Backend, lanes: list[Lane]) -> list:
    """Worker thread: step each lane's samples in order, one ``step_many`` per depth j.

    Each lane carries the filter as it was when the round was taken on the event loop: a
    session removed meanwhile has its filter closed only after this round (same FIFO worker).

    Returns, per lane, ``[(job, i, Estimate | Exception), ...]``; after a failure the
    remaining samples of the same job are skipped (not stepped).
    """
    out: list[list] = [[] for _ in lanes]
    dead: set[int] = set()  # ids of jobs that failed in this round
    for j in range(max(len(samples) for _, _, samples in lanes)):
        idx = [i for i, (_, _, samples) in enumerate(lanes)
               if j < len(samples) and id(samples[j][0]) not in dead]
        if not idx:
            break
        picks = [lanes[i][2][j] for i in idx]
        U = np.array([job.U[n] for job, n in picks])  # (B, 2)
        Y = np.array([job.Y[n] for job, n in picks])  # (B, 1)
        try:
            results = backend.timed_step_many([lanes[i][1] for i in idx], U, Y)
        except Exception as exc:  # a failed call as a whole: report it on every sample
            log.exception("%s step_many failed", backend.name)
            results = [exc] * len(idx)
        for i, (job, n), r in zip(idx, picks, results, strict=True):
            out[i].append((job, n, r))
            if not isinstance(r, Estimate):
                dead.add(id(job))
    return out


def _error_for(r: BaseException, job: Job, n: int, k: int) -> EvapError:
    """The client-facing error of sample n of ``job`` that would have been sample k."""
    where = f"sample {n} of the request" if job.n > 1 else "the sample"
    applied = f"; samples 0..{n - 1} of it were applied" if n > 0 else ""
    if isinstance(r, FloatingPointError):
        return NonFiniteEstimateError(f"{where} (k={k}) gives a non-finite estimate and was not "
                                 f"applied{applied}; the session is unchanged by it")
    if isinstance(r, ValueError):
        return InvalidInputError(f"{where} (k={k}): {r}{applied}")
    if isinstance(r, EvapError):
        return r
    return InternalError(f"{where} (k={k}) failed: {type(r).__name__}: {r}{applied}")


class MicroBatcher:
    """Rounds of batched steps for the sessions of one backend (see the module docstring)."""

    def __init__(self, backend: Backend, metrics: Metrics,
                 on_estimate: Callable[[Queued, Estimate], None] | None = None):
        self.backend = backend
        self.metrics = metrics
        self.on_estimate = on_estimate
        self._ready: dict[Queued, float] = {}  # insertion-ordered: session -> oldest arrival
        self._wake = asyncio.Event()
        self._task: asyncio.Task | None = None
        self._inflight: list = []  # the lanes of the round in the worker thread now
        self._after: list[Callable[[], None]] = []  # to call once the round is applied

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name=self.backend.name)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        for _, _, samples in self._inflight:  # their results will never be applied
            for job, _ in samples:
                job.fail(ShuttingDownError("the service shut down"))
        self._inflight = []
        self._after = []  # never called: a round's filters may have stepped unapplied

    def notify(self, session: Queued) -> None:
        """``session`` may have queued samples: schedule it (no-op until its filter is open)."""
        q = session.queue
        if session.filter is None or session.closed or q.busy or not q:
            return
        if session not in self._ready:
            self._ready[session] = q.oldest_arrival()
            self._wake.set()

    def discard(self, session: Queued) -> None:
        self._ready.pop(session, None)

    @property
    def idle(self) -> bool:
        """No session scheduled and no round in flight."""
        return not self._ready and not self._inflight

    def after_round(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` on the event loop at once if no round is in flight, else right after
        the round's results are applied (no session of this backend in a round then)."""
        if not self._inflight:
            fn()
        else:
            self._after.append(fn)

    def _run_after(self) -> None:
        fns, self._after = self._after, []
        for fn in fns:
            try:
                fn()
            except Exception:
                log.exception("after-round callback %r failed", fn)

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        b = self.backend
        while True:
            await self._wake.wait()
            self._wake.clear()
            while self._ready:
                if b.window_s > 0 and len(self._ready) < b.max_batch:
                    delay = next(iter(self._ready.values())) + b.window_s - time.monotonic()
                    if delay > 0:  # let the sessions whose samples arrive together gather
                        await asyncio.sleep(delay)
                lanes = self._take()
                if not lanes:
                    continue
                self._inflight = lanes
                try:
                    if b.inline:
                        results = _run_round(b, lanes)
                    else:
                        results = await loop.run_in_executor(b.executor, _run_round, b, lanes)
                except Exception as exc:  # the loop must survive anything
                    log.exception("%s round failed", b.name)
                    results = [[(job, n, exc) for job, n in samples] for _, _, samples in lanes]
                self._inflight = []
                self._apply(lanes, results)
                if self._after:
                    self._run_after()

    def _take(self) -> list[Lane]:
        sessions = list(itertools.islice(self._ready, self.backend.max_batch))
        for session in sessions:
            del self._ready[session]
        return self._take_from(sessions)

    def _take_from(self, sessions: list[Queued]) -> list[Lane]:
        lanes = []
        for session in sessions:
            samples = session.queue.take(self.backend.per_session)
            if samples:
                lanes.append((session, session.filter, samples))
        return lanes

    def _apply(self, lanes, results) -> None:
        """Event loop: commit the estimates to the sessions, resolve jobs, publish."""
        counts: Counter[str] = Counter()
        for (session, _, _), items in zip(lanes, results, strict=True):
            session.queue.round_done()
            for job, n, r in items:
                if session.closed:
                    job.fail(session.closed_error())
                    continue
                if isinstance(r, Estimate):
                    if job.gaps is not None and job.gaps[n]:
                        r = dataclasses.replace(r, gap_periods=int(job.gaps[n]))
                    # The filter has stepped: commit, even if nobody waits for the answer
                    # (an HTTP client that went away), so the session stays consistent.
                    session.commit(r, job.U[n], job.Y[n])
                    job.estimates.append(r)
                    counts[job.transport] += 1
                    if self.on_estimate is not None:
                        self.on_estimate(session, r)
                    if len(job.estimates) == job.n and not job.future.done():
                        job.future.set_result(job.estimates)
                else:
                    err = _error_for(r, job, n, session.k + 1)
                    job.fail(err)
                    session.queue.drop(job)  # its samples not taken yet are dropped
            self.notify(session)
        for transport, c in counts.items():
            self.backend.samples[transport].inc(c)
