"""The live estimate streams of ``GET /sessions/{id}/events`` (server-sent events).

The :class:`EventHub` is one of the session store's estimate listeners: each committed
estimate is formatted once, as the same JSON object that is published on Zenoh
(:func:`service.wire.codec.estimate_payload`), and appended to the queue of every reader of its
session. Nothing here ever waits for a reader: a reader's queue holds at most
``EVAP_EVENTS_QUEUE`` events, and when it is full the oldest is dropped, counted for the reader
(an ``event: dropped`` message with its running total precedes the next event it gets) and in
``evap_events_dropped_total``. So a slow or vanished reader costs a bounded queue and never
slows the service. A reader is removed when its client disconnects, and its stream ends (after
its queued events and an ``event: closed`` message) when the session is deleted or evicted.
A replica also counts here the streams it relays from another replica
(:meth:`EventHub.open_relayed`, :mod:`service.cluster.streams`): the same maximum, and the
same end on an exit signal.

Wire format, one event per estimate::

    id: <k>
    data: {"session_id": ..., "k": ..., "x_hat": [...], "x_std": [...], "backend": ...}

(``in_support`` too for ``meta_filter``; ``?with_sample=1`` adds the sample's ``u`` and ``y``,
which the dashboard plots). A comment line is sent every ``HEARTBEAT_S`` seconds of silence.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections import deque
from collections.abc import AsyncIterator
from typing import TYPE_CHECKING

from service.core.errors import EvapError
from service.core.exit_signals import chain_exit_signals
from service.wire.codec import estimate_payload

if TYPE_CHECKING:
    from filters.base import Estimate
    from service.core.metrics import Metrics
    from service.core.session import Session
    from service.settings import Settings

HEARTBEAT_S = 15.0  # a comment this often keeps proxies from closing an idle stream
SHUTDOWN = "closed: the service shut down"


class TooManyReadersError(EvapError):
    status, kind = 503, "too_many_readers"


def sse(data: str, event: str | None = None, event_id: int | None = None) -> str:
    """One server-sent event (``data`` holds no newline: it is compact JSON)."""
    head = (f"event: {event}\n" if event else "") + (f"id: {event_id}\n" if event_id is not None
                                                      else "")
    return f"{head}data: {data}\n\n"


async def woken(wake: asyncio.Event, timeout: float) -> bool:
    """Until ``wake`` is set (True), or False after ``timeout`` s."""
    with contextlib.suppress(TimeoutError):
        async with asyncio.timeout(timeout):
            await wake.wait()
            return True
    return False


class Reader:
    """One client's stream: its bounded queue of formatted events and why it ends."""

    def __init__(self, session_id: str, maxlen: int, with_sample: bool):
        self.session_id = session_id
        self.with_sample = with_sample
        self.maxlen = maxlen
        self.queue: deque[str] = deque()
        self.dropped = 0  # events dropped for this reader so far
        self.reported = 0  # ... of which the reader has been told
        self.ended: str | None = None  # why the stream ends (the session was removed)
        self.closed = False  # forgotten by the hub
        self._wake = asyncio.Event()

    def push(self, event: str) -> bool:
        """Queue ``event``; True if the queue was full and its oldest event was dropped."""
        full = len(self.queue) >= self.maxlen
        if full:
            self.queue.popleft()
            self.dropped += 1
        self.queue.append(event)
        self._wake.set()
        return full

    def end(self, why: str) -> None:
        self.ended = why
        self._wake.set()

    async def wait(self, timeout: float) -> bool:
        """Until something is queued or the stream ends; False after ``timeout`` s of nothing."""
        self._wake.clear()
        if self.queue or self.ended:
            return True
        return await woken(self._wake, timeout)


class EventHub:
    """Readers by session; the store's estimate and close listener (see the module doc)."""

    def __init__(self, settings: Settings, metrics: Metrics):
        self.queue_size = settings.events_queue
        self.max_readers = settings.max_event_readers
        self.metrics = metrics
        self._readers: dict[str, set[Reader]] = {}
        self._relayed: set = set()  # streams relayed from another replica (their ``end(why)``)
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def open(self, session: Session, with_sample: bool = False) -> Reader:
        if session.closed:
            raise session.closed_error()
        self._check_room()
        reader = Reader(session.id, self.queue_size, with_sample)
        self._readers.setdefault(session.id, set()).add(reader)
        self._set_count(self._count + 1)
        return reader

    def close(self, reader: Reader) -> None:
        """Forget ``reader`` (its client went away or its stream ended); idempotent."""
        if reader.closed:
            return
        reader.closed = True
        readers = self._readers.get(reader.session_id)
        if readers is not None and reader in readers:
            readers.discard(reader)
            if not readers:
                del self._readers[reader.session_id]
        self._set_count(self._count - 1)

    def open_relayed(self, stream) -> None:
        """Count a stream this replica relays from the session's owner (an object with
        ``end(why)``) against the same maximum; :meth:`end_all` ends it too."""
        self._check_room()
        self._relayed.add(stream)
        self._set_count(self._count + 1)

    def close_relayed(self, stream) -> None:
        """Forget a relayed stream; idempotent."""
        if stream in self._relayed:
            self._relayed.discard(stream)
            self._set_count(self._count - 1)

    def _check_room(self) -> None:
        if self._count >= self.max_readers:
            raise TooManyReadersError(f"{self.max_readers} event streams are open (the maximum, "
                                      "EVAP_MAX_EVENT_READERS)")

    def _set_count(self, n: int) -> None:
        self._count = n
        self.metrics.event_readers.set(n)

    # --- store listeners (event loop) ----------------------------------------------------
    def publish(self, s: Session, est: Estimate) -> None:
        readers = self._readers.get(s.id)
        if not readers:
            return
        payload = estimate_payload(s.id, s.backend.name, est, s.backend.plant.name)
        plain = with_sample = None
        for r in readers:
            if r.with_sample:
                if with_sample is None:
                    # the sample of this estimate: committed just before
                    row = s.window.split(s.window.last())
                    with_sample = sse(json.dumps({**payload, "u": row["u"].tolist(),
                                                  "y": row["y"].tolist()}), event_id=est.k)
                event = with_sample
            else:
                if plain is None:
                    plain = sse(json.dumps(payload), event_id=est.k)
                event = plain
            if r.push(event):
                self.metrics.events_dropped.inc()

    def session_closed(self, s: Session) -> None:
        # Unhooked now, not when each stream finishes: a new session under the same id must
        # not feed a reader of the old one that is still flushing to a slow client.
        for r in self._readers.pop(s.id, ()):
            r.end(s.closed or "closed")

    def end_all(self, why: str = SHUTDOWN) -> None:
        for readers in self._readers.values():
            for r in readers:
                r.end(why)
        for stream in self._relayed:
            stream.end(why)

    def end_on_exit_signals(self, loop: asyncio.AbstractEventLoop) -> None:
        """End every stream as soon as SIGINT or SIGTERM arrives, before the server's own
        handler runs.

        Why: uvicorn waits for open responses to finish before it runs the app's shutdown, and
        an event stream never finishes; without this, stopping a service with a dashboard open
        would hang until ``--timeout-graceful-shutdown`` cancels the stream. The server's
        handler (installed with ``signal.signal`` while it serves) is chained, not replaced,
        and it restores its predecessors itself on exit (:func:`chain_exit_signals`).
        """
        def make_handler(previous):
            def handler(signum, frame):
                loop.call_soon_threadsafe(self.end_all)
                previous(signum, frame)
            return handler

        chain_exit_signals(make_handler)

    # --- one response ----------------------------------------------------------------------
    async def stream(self, reader: Reader) -> AsyncIterator[str]:
        """The event-stream body for ``reader``; it is closed when the body ends or the
        client disconnects (the response cancels this generator)."""
        try:
            while True:
                if reader.queue:
                    chunk = []
                    if reader.dropped != reader.reported:
                        reader.reported = reader.dropped
                        chunk.append(sse(json.dumps({"dropped": reader.dropped}), "dropped"))
                    chunk.extend(reader.queue)  # everything queued, in one write
                    reader.queue.clear()
                    yield "".join(chunk)
                elif reader.ended:
                    yield sse(json.dumps({"session_id": reader.session_id,
                                          "reason": reader.ended}), "closed")
                    return
                elif not await reader.wait(HEARTBEAT_S):
                    yield ": keep-alive\n\n"
        finally:
            self.close(reader)
