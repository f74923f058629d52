"""The service's Zenoh publications: one thread, a publisher per key, nothing lost silently.

Every estimate (``evap/<id>/x_hat``) and error message (``evap/<id>/error``) goes through a
bounded queue to one publisher thread, so the event loop never waits on the network. The
queue is a deque (appends are atomic under the GIL, no lock) and the thread is woken only
when it sleeps: with a ``queue.Queue`` (a lock and a condition per message) py-spy found a
fifth of the event loop's samples in ``put`` under a Zenoh burst.

- Each key has its own declared publisher with *blocking* congestion control: when Zenoh's
  transmission queue is full the thread waits for it to drain. (Zenoh's default for a put is
  to drop the message then, silently: under a burst some estimates never left the service.)
  A session's publishers are cached while it is open and undeclared once it is closed (a
  sweep every ``SWEEP_S``); a message of a closed or unknown session is a one-off put, with
  the same congestion control.
- The queue in front of the thread holds ``EVAP_ZENOH_QUEUE`` messages at most. What cannot be
  queued is not published: it is counted (``evap_zenoh_dropped_total{reason}``) and, per
  session, reported on ``evap/<id>/error`` within ``SWEEP_S`` (``n_lost``, and which k in
  ``detail``). The bridge reports the sample messages its inbox had no room for the same way.
- ``evap_zenoh_published_total{topic}`` counts the messages handed to Zenoh (``put``
  returned), not the calls; the thread adds its count each time its queue runs empty and at
  least every ``SWEEP_S``.
- The event loop lends the thread its time (:meth:`Publications.lend`, at most once a
  millisecond: :data:`service.zenoh.bridge.LEND_EVERY_S`): after the loop has queued
  estimates it waits, with the GIL released, until the thread has emptied its queue,
  ``LEND_MAX_S`` at most. Why: ``put`` releases the GIL, so a thread that puts while the loop
  is busy gets the GIL back only when the loop lets go of it (at its next wait on the network,
  or when the interpreter forces a switch, every 5 ms): about one put per turn, and under a
  burst the queue grew to thousands of estimates behind the loop. While the loop waits, the
  puts run back to back. A wait that times out means the network is congested (``put``
  blocks): the loop then stops waiting until the thread has caught up, so a stalled
  subscriber costs the loop ``LEND_MAX_S`` once, never a stall of its own.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import zenoh

from service.wire.codec import x_hat_payload

if TYPE_CHECKING:
    from filters.base import Estimate
    from service.core.metrics import Metrics
    from service.core.session import Session

log = logging.getLogger("evap.zenoh")

SWEEP_S = 1.0  # how often the publishers of closed sessions are undeclared
LEND_MAX_S = 0.02  # the longest the event loop waits for the publisher thread (lend)
MAX_LOSS_RECORDS = 4096  # sessions with unreported losses at most (bounded memory)
BLOCK = zenoh.CongestionControl.BLOCK


@dataclass
class Loss:
    """Messages of one session that could not be queued, not yet reported."""

    n: int = 0
    first_k: int | None = None
    last_k: int | None = None

    def add(self, k: int | None) -> None:
        self.n += 1
        if k is not None:
            self.first_k = k if self.first_k is None else self.first_k
            self.last_k = k

    def detail(self, reason: str) -> str:
        ks = f" (k = {self.first_k}..{self.last_k})" if self.first_k is not None else ""
        return LOSSES[reason].format(n=self.n, ks=ks)


# reason -> the report on evap/<id>/error
LOSSES = {
    "publish_queue_full": "{n} estimates{ks} were not published: the service's Zenoh "
                          "publication queue was full (EVAP_ZENOH_QUEUE)",
    "inbox_full": "{n} sample messages were dropped on arrival and never applied: the "
                  "service's Zenoh inbox was full (EVAP_ZENOH_QUEUE)",
}


class Publications:
    """The publisher thread and its bounded queue (see the module docstring)."""

    def __init__(self, session: zenoh.Session, metrics: Metrics, maxsize: int):
        self._z = session
        self._metrics = metrics
        self._queue: collections.deque = collections.deque()  # (key, owner, body, topic)
        self._maxsize = maxsize
        self._wake = threading.Event()
        self._sleeping = False  # the thread is (about to be) waiting on _wake
        self._emptied = threading.Event()  # set by the thread each time its queue runs empty
        self._congested = False  # a lend timed out; cleared once the queue runs empty
        self._closing = False
        self._losses: dict[tuple[str, str], Loss] = {}  # (session id, reason) -> Loss
        self._lock = threading.Lock()  # guards _losses (written from any thread)
        # publisher thread only:
        self._pubs: dict[str, tuple[zenoh.Publisher, Session]] = {}  # key -> (pub, owner)
        self._thread = threading.Thread(target=self._run, name="evap-zenoh-pub", daemon=True)
        published = metrics.zenoh_published
        self._published = {t: published.labels(topic=t) for t in ("x_hat", "error")}
        self._n_published = dict.fromkeys(self._published, 0)  # not yet added to the counters

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Publish what is queued, then undeclare every publisher (blocking: a thread's job)."""
        self._closing = True
        self._wake.set()
        self._thread.join()

    @property
    def n_declared(self) -> int:
        return len(self._pubs)

    # --- any thread -----------------------------------------------------------------------
    def estimate(self, s: Session, est: Estimate, extra: dict | None = None) -> None:
        """Queue an estimate without waking the thread: the caller lends it its time
        (:meth:`lend`, which wakes it) once it has queued what it has. Waking it once per
        estimate took 15 % of the event loop's samples (an Event's lock and a futex call each;
        py-spy on the service under ``benchmarks.load``'s HTTP leg, where every request's
        round has one estimate)."""
        b = s.backend
        self._enqueue(f"evap/{s.id}/x_hat", s, (s.id, est, b.name, extra, b.plant.name),
                      "x_hat", est.k, wake=False)

    def error(self, sid: str, owner: Session | None, kind: str, detail: str,
              **extra) -> None:
        body = json.dumps({"session_id": sid, "error": kind, "detail": detail, **extra})
        self._enqueue(f"evap/{sid}/error", owner, body, "error", None)

    def lost(self, sid: str, reason: str, k: int | None = None) -> None:
        """Count a message of ``sid`` lost for ``reason`` (a key of LOSSES); reported later."""
        self._metrics.zenoh_dropped.labels(reason=reason).inc()
        with self._lock:
            loss = self._losses.get((sid, reason))
            if loss is None:
                if len(self._losses) >= MAX_LOSS_RECORDS:
                    return  # counted, not reported: memory stays bounded
                loss = self._losses[(sid, reason)] = Loss()
            loss.add(k)

    def _enqueue(self, key: str, owner, body, topic: str, k: int | None,
                 wake: bool = True) -> None:
        if len(self._queue) >= self._maxsize:  # bounded: a stalled network never grows memory
            sid = key.split("/")[1]
            if topic == "x_hat":
                self.lost(sid, "publish_queue_full", k)
            else:  # an error message that cannot be queued: counted only
                self._metrics.zenoh_dropped.labels(reason="publish_queue_full").inc()
            return
        self._queue.append((key, owner, body, topic))
        # Append, then look: the thread says it sleeps, then looks once more before it
        # waits, so (the GIL orders the two) one of the two sides always sees the other.
        if wake and self._sleeping:
            self._wake.set()

    def lend(self, max_s: float = LEND_MAX_S) -> None:
        """The event loop's thread, after queueing: wait (GIL released) until the publisher
        thread has emptied the queue, ``max_s`` at most (see the module docstring)."""
        if not self._queue:
            return
        if self._congested:  # no waiting; the thread is busy, or (just caught up) wakes here
            if self._sleeping:
                self._wake.set()
            return
        self._emptied.clear()  # cleared, then the thread woken: it sets it once empty again
        if self._sleeping:
            self._wake.set()
        if not self._emptied.wait(max_s):
            self._congested = True  # put is blocking: no more waiting until it caught up

    def flush(self, timeout_s: float) -> bool:
        """Blocking (a thread's job): wait until everything queued has been handed to Zenoh,
        ``timeout_s`` at most; True if it was."""
        deadline = time.monotonic() + timeout_s
        while self._queue:
            self._emptied.clear()
            if self._sleeping:
                self._wake.set()
            if not self._emptied.wait(max(0.0, deadline - time.monotonic())):
                return not self._queue
        return True

    # --- publisher thread -------------------------------------------------------------------
    def _run(self) -> None:
        due = time.monotonic() + SWEEP_S  # the next housekeeping: loss reports, sweep
        pending = self._queue
        while True:
            if not pending:
                self._congested = False
                self._emptied.set()
                self._count_published()
                if self._closing:
                    break
                self._sleeping = True
                if not pending and not self._closing:
                    self._wake.wait(timeout=max(0.0, due - time.monotonic()))
                self._sleeping = False
                self._wake.clear()
            while pending:  # in arrival order, with housekeeping at least every SWEEP_S
                self._publish(*pending.popleft())
                if time.monotonic() >= due:
                    break
            now = time.monotonic()
            if now >= due:
                # Losses are reported every SWEEP_S: one message per session and period
                # under a sustained overload, not one per loss.
                if self._losses:
                    self._report_losses()
                self._sweep()
                self._count_published()
                due = now + SWEEP_S
        self._report_losses()
        self._count_published()
        for pub, _ in self._pubs.values():
            self._undeclare(pub)
        self._pubs.clear()

    def _count_published(self) -> None:
        # Counters added to in bulk: a prometheus counter takes a lock, and one increment
        # per message in two threads convoyed on it under a burst (see the bridge's _drain).
        for topic, n in self._n_published.items():
            if n:
                self._published[topic].inc(n)
                self._n_published[topic] = 0

    def _publish(self, key: str, owner: Session | None, body, topic: str) -> None:
        payload = x_hat_payload(*body) if topic == "x_hat" else body
        try:
            entry = self._pubs.get(key)
            if entry is not None:
                entry[0].put(payload)
            elif owner is not None and not owner.closed:
                pub = self._z.declare_publisher(key, congestion_control=BLOCK)
                self._pubs[key] = (pub, owner)
                pub.put(payload)
            else:  # a closed or unknown session: no publisher to keep
                self._z.put(key, payload, congestion_control=BLOCK)
        except Exception:  # one bad publication must not stop the thread
            log.exception("cannot publish on %s", key)
            self._metrics.zenoh_dropped.labels(reason="publish_failed").inc()
            return
        self._n_published[topic] += 1

    def _report_losses(self) -> None:
        with self._lock:
            losses, self._losses = self._losses, {}
        for (sid, reason), loss in losses.items():
            body = json.dumps({"session_id": sid, "error": reason, "detail": loss.detail(reason),
                               "n_lost": loss.n})
            entry = self._pubs.get(f"evap/{sid}/error")
            self._publish(f"evap/{sid}/error", entry[1] if entry else None, body, "error")

    def _sweep(self) -> None:
        """Undeclare the publishers of closed sessions."""
        for key in [key for key, (_, owner) in self._pubs.items() if owner.closed]:
            self._undeclare(self._pubs.pop(key)[0])

    @staticmethod
    def _undeclare(pub: zenoh.Publisher) -> None:
        try:
            pub.undeclare()
        except Exception:  # the session may be closing: nothing left to free
            log.debug("undeclare failed", exc_info=True)
