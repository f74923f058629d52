"""Event streams on any replica (SPEC 9): ``GET /sessions/<id>/events`` of a session another
replica owns, relayed from its owner and answered as if local.

A forwarded request (:mod:`.forwarding`) is a Zenoh query, and a query has one answer; an event
stream never ends. So the relay sends the query with a **stream key** of its own,
``evap/@replicas/<relay>/events/<uuid4 hex>``, on which it has first declared a subscriber and
a liveliness token:

- **The owner** (:class:`OwnerStream`) runs the request through its own app, as any forwarded
  request: the key, the tenant's scope, ``404``, ``503`` too many readers are the owner's
  code. An answer that is not a ``200`` event stream is the query's reply, as always. A
  stream's status and headers are the reply at once; then each body chunk the app yields is
  put on the stream key, framed with a kind and a sequence number, reliably and with blocking
  congestion control from one thread (:class:`Sender`: the loop never waits on Zenoh; one put
  in flight per stream, so a stream that cannot be sent makes its hub reader drop, as a slow
  client does), and an end marker once the body ends (the session deleted, evicted or handed
  over, the service stopping: the chunk before it holds the ``event: closed``). When the
  relay's token goes (its client went away, the relay died) or does not show up within
  ``TOKEN_WAIT_S``, the app sees its client disconnect: the hub forgets the reader.
- **The relay** (:class:`RelayedStream`) writes the status and headers, then the chunks in
  order. Its queue is bounded like a hub reader's: ``EVAP_EVENTS_QUEUE`` estimate events, the
  oldest chunks dropped, counted in ``evap_events_dropped_total`` and told in
  ``event: dropped`` (whose running total adds the owner's drops and the relay's), so a slow
  client never holds up Zenoh or the owner. It counts against ``EVAP_MAX_EVENT_READERS``
  (:meth:`service.http.sse.EventHub.open_relayed`) and ends on an exit signal as local streams
  do. When the owner goes (its replica token gone from the view, for ``GONE_GRACE_S``; this
  replica isolated; a gap in the sequence; or nothing heard, not even a heartbeat, for
  ``HEARTBEAT_S + SILENCE_MARGIN_S``) it ends the stream with an ``event: closed`` saying so:
  the client reconnects, to any replica.

Threads: the Zenoh callbacks (chunks, tokens) take a lock, touch a deque and hand wake-ups to
the loop with ``call_soon_threadsafe``; they never block.

May import Zenoh, :mod:`service.http.sse` (the wire format, the heartbeat period),
:mod:`.ownership` and the standard library.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import queue
import re
import struct
import threading
import time
import uuid
from collections import deque
from collections.abc import AsyncIterator, Callable
from typing import TYPE_CHECKING

import zenoh

from service.cluster.ownership import REPLICA_ID
from service.http.sse import HEARTBEAT_S, sse, woken

if TYPE_CHECKING:
    from prometheus_client import Counter
    from starlette.types import ASGIApp, Receive, Scope, Send

log = logging.getLogger("evap.cluster")

HEADER = struct.Struct(">BQ")  # each message on a stream key: kind, sequence number, chunk
DATA, END = 0, 1
SILENCE_MARGIN_S = 10.0  # beyond the owner's heartbeat period: the owner is taken for gone
GONE_GRACE_S = 0.5  # after the owner's token went: its last chunks may still be on their way
POLL_S = 0.5  # an idle relayed stream checks its owner this often
TOKEN_WAIT_S = 5.0  # the owner stops a stream whose relay's token it has not seen by then
MATCH_WAIT_S = 2.0  # the owner waits this long at most for the relay's subscriber to match
STREAM_KEY = re.compile(rf"evap/@replicas/({REPLICA_ID.pattern})/events/[0-9a-f]{{32}}")
_DROPPED = b"event: dropped\n"
BLOCK = zenoh.CongestionControl.BLOCK
RELIABLE = zenoh.Reliability.RELIABLE


def stream_key(relay_id: str) -> str:
    return f"evap/@replicas/{relay_id}/events/{uuid.uuid4().hex}"


def check_stream_key(key: object, relay_id: object) -> str:
    """``key`` if it is a stream key of replica ``relay_id``, else :class:`ValueError` (the owner
    puts on no other key a query names)."""
    m = STREAM_KEY.fullmatch(key) if isinstance(key, str) else None
    if m is None or m.group(1) != relay_id:
        raise ValueError(f"not a stream key of replica {relay_id!r}: {key!r}")
    return key


def _estimates(chunk: bytes) -> int:
    """Estimate events in a chunk of the hub's stream (each one, and only those, has an id)."""
    return chunk.count(b"\nid: ") + chunk.startswith(b"id: ")


def _owner_dropped(chunk: bytes) -> tuple[int | None, bytes]:
    """The owner's running total of dropped events if ``chunk`` begins with its
    ``event: dropped`` (the hub puts it first), and the chunk without it."""
    if not chunk.startswith(_DROPPED):
        return None, chunk
    head, _, rest = chunk.partition(b"\n\n")
    try:
        return int(json.loads(head.split(b"\ndata: ", 1)[1])["dropped"]), rest
    except (IndexError, KeyError, TypeError, ValueError):
        return None, chunk


def _settle(fut: asyncio.Future, err: BaseException | None) -> None:
    if not fut.done():
        if err is None:
            fut.set_result(None)
        else:
            fut.set_exception(err)


class Sender:
    """The owner's one thread for the puts of every relayed stream (blocking congestion
    control: it may wait for Zenoh's queue to drain; the event loop never does)."""

    def __init__(self):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._closed = False

    async def put(self, publisher: zenoh.Publisher, payload: bytes) -> None:
        """Until Zenoh has taken ``payload``; raises what ``put`` raised."""
        if self._closed:
            raise RuntimeError("the relayed streams' sender is closed")
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="evap-stream-sender",
                                            daemon=True)
            self._thread.start()
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._queue.put((publisher.put, payload, loop, fut))
        await fut

    def undeclare(self, publisher: zenoh.Publisher) -> None:
        """Undeclare ``publisher`` after the puts queued before (from the thread)."""
        if self._thread is None or self._closed:
            with contextlib.suppress(Exception):
                publisher.undeclare()
        else:
            self._queue.put((lambda _: publisher.undeclare(), None, None, None))

    def close(self) -> None:
        self._closed = True
        if self._thread is not None:
            self._queue.put(None)

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            call, payload, loop, fut = item
            err = None
            try:
                call(payload)
            except Exception as exc:  # a closed session, an undeclared publisher
                err = exc
            if loop is not None:
                with contextlib.suppress(RuntimeError):  # the loop is closed
                    loop.call_soon_threadsafe(_settle, fut, err)


class OwnerStream:
    """The owner's side of one relayed stream (see the module docstring)."""

    def __init__(self, z: zenoh.Session, key: str, sender: Sender):
        self.z, self.key, self.sender = z, key, sender
        self.stop = asyncio.Event()  # the relay is gone: the app sees a disconnect
        self._loop = asyncio.get_running_loop()
        self._seen = False  # the relay's token was seen

    async def run(self, app: ASGIApp, scope: Scope, body: bytes,
                  started: Callable[[int, list[list[str]]], None]
                  ) -> tuple[int, list[list[str]], bytes] | None:
        """Run the request through ``app``. An answer that is not an event stream comes back
        whole; a stream is announced with ``started(status, headers)`` (the query's reply),
        put on the stream key chunk by chunk, and None comes back once it ended."""
        watch = self.z.liveliness().declare_subscriber(self.key, self._on_token, history=True)
        late = self._loop.call_later(TOKEN_WAIT_S, self._check_seen)
        publisher: zenoh.Publisher | None = None
        seq, sent = 0, False
        status, headers, chunks = 500, [], []

        async def receive():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            await self.stop.wait()
            return {"type": "http.disconnect"}

        async def send(message):
            nonlocal status, headers, publisher, seq
            if message["type"] == "http.response.start":
                status = message["status"]
                headers = [[k.decode("latin-1"), v.decode("latin-1")]
                           for k, v in message.get("headers", [])]
                if status == 200 and any(k.lower() == "content-type" and
                                         v.startswith("text/event-stream") for k, v in headers):
                    publisher = self.z.declare_publisher(self.key, congestion_control=BLOCK,
                                                         reliability=RELIABLE)
                    await self._matched(publisher)
                    started(status, headers)
            elif message["type"] == "http.response.body":
                chunk = message.get("body", b"")
                if publisher is None:
                    chunks.append(chunk)
                elif chunk and not self.stop.is_set():
                    await self.sender.put(publisher, HEADER.pack(DATA, seq) + bytes(chunk))
                    seq += 1

        try:
            await app(scope, receive, send)
            if publisher is not None and not self.stop.is_set():
                await self.sender.put(publisher, HEADER.pack(END, seq))
        except Exception:
            if publisher is None:
                raise  # not streaming yet: answered as a failed forwarded request
            log.warning("a relayed event stream (%s) failed", self.key, exc_info=True)
        finally:
            late.cancel()
            if publisher is not None:
                self.sender.undeclare(publisher)
            await asyncio.to_thread(watch.undeclare)
        return None if publisher is not None else (status, headers, b"".join(chunks))

    async def _matched(self, publisher: zenoh.Publisher) -> None:
        """Until the relay's subscriber matches ``publisher`` (``MATCH_WAIT_S`` at most): it
        was declared before the query, so this is at once unless declarations lag."""
        if publisher.matching_status.matching:
            return
        matched = asyncio.Event()

        def on_status(status) -> None:  # a Zenoh thread
            if status.matching:
                with contextlib.suppress(RuntimeError):
                    self._loop.call_soon_threadsafe(matched.set)

        listener = publisher.declare_matching_listener(on_status)
        try:
            if not publisher.matching_status.matching:
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(MATCH_WAIT_S):
                        await matched.wait()
        finally:
            await asyncio.to_thread(listener.undeclare)

    def _on_token(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: the relay's token appeared or went."""
        if sample.kind == zenoh.SampleKind.PUT:
            self._seen = True
        else:
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self.stop.set)

    def _check_seen(self) -> None:
        if not self._seen:
            log.info("relayed event stream %s: the relay's token never showed up; stopped",
                     self.key)
            self.stop.set()


class RelayedStream:
    """The relay's side of one stream: the owner's chunks as they arrive (a Zenoh thread), in
    a bounded queue; why the stream ends."""

    def __init__(self, session_id: str, owner: str, maxlen: int, dropped: Counter):
        self.session_id, self.owner, self.maxlen = session_id, owner, maxlen
        self._dropped_total = dropped  # evap_events_dropped_total
        self._loop = asyncio.get_running_loop()
        self._lock = threading.Lock()
        self._chunks: deque[tuple[bytes, int]] = deque()  # (chunk, its estimate events)
        self._events = 0  # estimate events queued
        self._next = 0  # the sequence number expected next
        self.dropped = 0  # estimate events dropped here (the client was slow)
        self.owner_dropped = 0  # the owner's running total, as its event: dropped told
        self.reported = 0  # the total the client was told
        self.ended: str | None = None  # why this replica ends the stream (event: closed)
        self.finished = False  # the owner's end marker came
        self.client_gone = False
        self.heard = time.monotonic()  # the owner's last message
        self._wake = asyncio.Event()
        self._wake_due = False  # a wake-up is on its way to the loop

    @contextlib.asynccontextmanager
    async def listening(self, z: zenoh.Session, relay_id: str) -> AsyncIterator[str]:
        """The stream key, with this stream's subscriber and liveliness token declared on it
        (before the query goes: the owner puts on it only after); both gone at the exit."""
        key = stream_key(relay_id)
        sub = z.declare_subscriber(key, self._on_sample)
        try:
            token = z.liveliness().declare_token(key)
            try:
                yield key
            finally:
                token.undeclare()  # the owner stops its reader now
        finally:
            await asyncio.to_thread(sub.undeclare)

    async def relay(self, send: Send, receive: Receive, owner_alive: Callable[[], bool]) -> None:
        """Write the chunks to the client (the response has started) until the owner ends the
        stream, this replica ends it (``event: closed``), or the client goes."""
        watcher = self._loop.create_task(self._watch_client(receive))
        gone_since = None
        try:
            while not self.client_gone:
                data = self._take()
                if data:
                    await send({"type": "http.response.body", "body": data, "more_body": True})
                elif self.finished:
                    break
                elif self.ended is not None:
                    closed = sse(json.dumps({"session_id": self.session_id,
                                             "reason": self.ended}), "closed")
                    await send({"type": "http.response.body", "body": closed.encode(),
                                "more_body": True})
                    break
                elif not await self._wait(POLL_S):
                    now = time.monotonic()
                    if owner_alive():
                        gone_since = None
                    else:
                        gone_since = now if gone_since is None else gone_since
                        if now - gone_since >= GONE_GRACE_S:
                            self._end(f"replica {self.owner}, which served this stream, went "
                                      "away: reconnect (to any replica)")
                    if now - self.heard > HEARTBEAT_S + SILENCE_MARGIN_S:
                        self._end(f"replica {self.owner}, which served this stream, sent "
                                  f"nothing for {now - self.heard:.0f} s: reconnect (to any "
                                  "replica)")
            if not self.client_gone:
                await send({"type": "http.response.body", "body": b"", "more_body": False})
        finally:
            watcher.cancel()

    def end(self, why: str) -> None:
        """End the stream with ``event: closed`` (the hub, on an exit signal)."""
        self._end(why)

    # --- internals ---------------------------------------------------------------------
    def _end(self, why: str) -> None:
        with self._lock:
            if self.ended is None and not self.finished:
                self.ended = why
        self._wake.set()

    async def _watch_client(self, receive: Receive) -> None:
        while (await receive())["type"] != "http.disconnect":
            pass
        self.client_gone = True
        self._wake.set()

    async def _wait(self, timeout: float) -> bool:
        """Until something is queued or the stream ends; False after ``timeout`` s of nothing."""
        self._wake.clear()
        if self._chunks or self.ended is not None or self.finished or self.client_gone:
            return True
        return await woken(self._wake, timeout)

    def _take(self) -> bytes:
        """What is queued, as one write, with the running total of dropped events (the owner's
        and ours) before the first event that follows a drop."""
        out = []
        with self._lock:
            self._wake_due = False
            for chunk, _ in self._chunks:
                total, rest = _owner_dropped(chunk)
                if total is not None:
                    self.owner_dropped = max(self.owner_dropped, total)
                both = self.owner_dropped + self.dropped
                if both != self.reported and rest and not rest.startswith(b":"):
                    self.reported = both
                    out.append(sse(json.dumps({"dropped": both}), "dropped").encode())
                out.append(rest)
            self._chunks.clear()
            self._events = 0
        return b"".join(out)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: queue a chunk of the owner's (bounded: the oldest go) or its end."""
        raw = sample.payload.to_bytes()
        if len(raw) < HEADER.size:
            return
        kind, seq = HEADER.unpack_from(raw)
        lost = 0
        with self._lock:
            if self.finished or self.ended is not None:
                return
            self.heard = time.monotonic()
            if seq != self._next:
                self.ended = (f"the stream from replica {self.owner} lost messages (got "
                              f"{seq}, expected {self._next}): reconnect")
            elif kind == END:
                self.finished = True
            else:
                self._next += 1
                chunk = raw[HEADER.size:]
                n = _estimates(chunk)
                self._chunks.append((chunk, n))
                self._events += n
                while len(self._chunks) > 1 and (self._events > self.maxlen
                                                 or len(self._chunks) > self.maxlen):
                    old, m = self._chunks.popleft()
                    self._events -= m
                    self.dropped += m
                    lost += m
                    total, _ = _owner_dropped(old)
                    if total is not None:
                        self.owner_dropped = max(self.owner_dropped, total)
            wake, self._wake_due = not self._wake_due, True
        if lost:
            self._dropped_total.inc(lost)
        if wake:
            with contextlib.suppress(RuntimeError):  # the loop is closed
                self._loop.call_soon_threadsafe(self._wake.set)
