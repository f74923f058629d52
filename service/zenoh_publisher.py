"""The service's Zenoh publications: one thread, a publisher per key, nothing lost silently.

Every estimate (``evap/<id>/x_hat``) and error message (``evap/<id>/error``) goes through a
bounded queue to one publisher thread, so the event loop never waits on the network.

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
  returned), not the calls.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import zenoh

from service.sessions import estimate_payload

if TYPE_CHECKING:
    from service.filters.base import Estimate
    from service.metrics import Metrics
    from service.sessions import Session

log = logging.getLogger("evap.zenoh")

SWEEP_S = 1.0  # how often the publishers of closed sessions are undeclared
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


def x_hat_payload(sid: str, est: Estimate, backend: str) -> str:
    # the one builder of the estimate's JSON, shared with /sessions/{id}/events
    return json.dumps(estimate_payload(sid, backend, est))


class Publications:
    """The publisher thread and its bounded queue (see the module docstring)."""

    def __init__(self, session: zenoh.Session, metrics: Metrics, maxsize: int):
        self._z = session
        self._metrics = metrics
        self._queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self._losses: dict[tuple[str, str], Loss] = {}  # (session id, reason) -> Loss
        self._lock = threading.Lock()  # guards _losses (written from any thread)
        # publisher thread only:
        self._pubs: dict[str, tuple[zenoh.Publisher, Session]] = {}  # key -> (pub, owner)
        self._thread = threading.Thread(target=self._run, name="evap-zenoh-pub", daemon=True)
        published = metrics.zenoh_published
        self._published = {t: published.labels(topic=t) for t in ("x_hat", "error")}

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Publish what is queued, then undeclare every publisher (blocking: a thread's job)."""
        self._queue.put(None)  # blocking put: the sentinel must get in even when full
        self._thread.join()

    @property
    def n_declared(self) -> int:
        return len(self._pubs)

    # --- any thread -----------------------------------------------------------------------
    def estimate(self, s: Session, est: Estimate) -> None:
        self._enqueue(f"evap/{s.id}/x_hat", s, (s.id, est, s.backend.name), "x_hat", est.k)

    def error(self, sid: str, owner: Session | None, kind: str, detail: str) -> None:
        body = json.dumps({"session_id": sid, "error": kind, "detail": detail})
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

    def _enqueue(self, key: str, owner, body, topic: str, k: int | None) -> None:
        try:
            self._queue.put_nowait((key, owner, body, topic))
        except queue.Full:  # bounded: a stalled network never grows the service's memory
            sid = key.split("/")[1]
            if topic == "x_hat":
                self.lost(sid, "publish_queue_full", k)
            else:  # an error message that cannot be queued: counted only
                self._metrics.zenoh_dropped.labels(reason="publish_queue_full").inc()

    # --- publisher thread -------------------------------------------------------------------
    def _run(self) -> None:
        report_due = sweep_due = time.monotonic() + SWEEP_S
        while True:
            try:
                item = self._queue.get(timeout=SWEEP_S)
            except queue.Empty:
                item = ()
            if item is None:
                break
            if item:
                self._publish(*item)
            now = time.monotonic()
            # Losses are reported every SWEEP_S: one message per session and period under a
            # sustained overload, not one per loss.
            if self._losses and now >= report_due:
                self._report_losses()
                report_due = now + SWEEP_S
            if now >= sweep_due:
                self._sweep()
                sweep_due = now + SWEEP_S
        self._report_losses()
        for pub, _ in self._pubs.values():
            self._undeclare(pub)
        self._pubs.clear()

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
        self._published[topic].inc()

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
