"""HTTP on any replica (SPEC 9): a request for a session another replica owns is forwarded to
its owner over Zenoh and answered as if local.

:class:`Forwarding` is an ASGI middleware in front of the whole app (so in front of both the
REST routers and the samples fast path: one function decides, :meth:`Forwarding.route`).
For ``/sessions/<id>`` and ``/sessions/<id>/...`` it
authenticates the request as the app would (:func:`service.access.authorize`, so the tenant
prefix of ``<id>`` is known), and then:

- the session is this replica's: the app answers;
- it is being taken over here (its samples held for the handoff): ``503`` with
  ``Retry-After: 1``, so that no sample is applied twice or before the state it follows;
- another replica owns it: the request (method, path, query, headers, body and the client's
  address) goes as a Zenoh query to ``evap/@replicas/<owner>/http``; the owner runs it
  through its own app, with ``x-evap-forwarded: <this replica>`` (never forwarded again: a
  forwarded request for a session the owner does not hold either is a ``503`` with
  ``Retry-After``, the view is settling) and its answer comes back unchanged;
- ``GET /sessions/<id>/events`` of another replica's session: the same query, with a stream
  key on which the owner puts the event stream's chunks, which this replica relays
  (:mod:`.streams`).

``GET /sessions`` asks every replica of the view the same way (this one through its own app)
and answers the union of their lists, sorted: the caller's sessions cluster-wide.

The owner checks the key again (the ``Authorization`` header travels with the request). The
queryable answers any Zenoh participant the router lets query ``evap/@replicas/*/http``:
give the router an access-control rule that only replicas may (docs/cluster.md).

May import Zenoh, the core's access, error and event-stream modules, the fast path's body
reader, :mod:`.streams` and the standard library.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import logging
import uuid
from typing import TYPE_CHECKING, Protocol

import zenoh

from service.access import Role, authorize
from service.cluster.streams import OwnerStream, RelayedStream, Sender, check_stream_key
from service.core.errors import EvapError, error_body
from service.core.tenancy import namespaced
from service.http.asgi import read_body, send_json
from service.http.sse import TooManyReadersError

if TYPE_CHECKING:
    from starlette.types import ASGIApp, Receive, Scope, Send

log = logging.getLogger("evap.cluster")

FORWARDED = b"x-evap-forwarded"
PREFIX = "/sessions/"
TIMEOUT_S = 30.0  # a forwarded request's answer waits at most this long
_KEPT_HEADERS = {b"authorization", b"content-type", b"accept", b"cookie", b"x-forwarded-for"}


def http_key(replica_id: str) -> str:
    return f"evap/@replicas/{replica_id}/http"


def _session_path(scope: Scope) -> tuple[str, str] | None:
    """``(<id>, <rest>)`` of ``/sessions/<id>`` or ``/sessions/<id>/<rest>``."""
    if scope["type"] != "http":
        return None
    path: str = scope["path"]
    root = scope.get("root_path", "")
    if root and path.startswith(root):
        path = path[len(root):]
    if not path.startswith(PREFIX):
        return None
    sid, _, rest = path[len(PREFIX):].partition("/")
    return (sid, rest) if sid else None


def path_session(scope: Scope) -> str | None:
    """The ``<id>`` of ``/sessions/<id>`` or ``/sessions/<id>/...``."""
    parts = _session_path(scope)
    return parts[0] if parts else None


def is_event_stream(scope: Scope) -> bool:
    """``GET /sessions/<id>/events``: relayed from its owner (a stream, not one answer)."""
    parts = _session_path(scope)
    return scope["method"] == "GET" and parts is not None and parts[1] == "events"


async def _send(send: Send, status: int, headers: list[tuple[bytes, bytes]],
                body: bytes) -> None:
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


async def _retry_later(send: Send, detail: str) -> None:
    await send_json(send, 503, error_body("unavailable", detail), {"Retry-After": "1"})


def _request(replica: Replica, scope: Scope, body: bytes) -> dict:
    """The forwarded form of a request (what the owner's :class:`Answering` runs)."""
    return {"method": scope["method"], "path": scope["path"],
            "query": scope.get("query_string", b"").decode("latin-1"),
            "headers": [[k.decode("latin-1"), v.decode("latin-1")]
                        for k, v in scope["headers"] if k in _KEPT_HEADERS],
            "client": list(scope["client"]) if scope.get("client") else None,
            "body": base64.b64encode(body).decode(), "from": replica.replica_id}


def _replay(body: bytes) -> Receive:
    """A ``receive`` that gives ``body`` (already read) once."""
    done = False

    async def receive():
        nonlocal done
        if done:
            await asyncio.Event().wait()
        done = True
        return {"type": "http.request", "body": body, "more_body": False}
    return receive


def _local_id(replica: Replica, scope: Scope) -> str:
    """A new session id (uuid4 hex, as the store would pick) that this replica owns, so
    that the session is created where it will live (about n tries for n replicas)."""
    try:
        who = authorize(scope, scope["app"].state.access, Role.writer)
        tenant = who.scope
    except EvapError:
        tenant = None  # the app refuses the request anyway
    for _ in range(1000):
        sid = uuid.uuid4().hex
        if replica.is_local(namespaced(tenant, sid) if tenant else sid):
            return sid
    return uuid.uuid4().hex


class Replica(Protocol):
    """What forwarding needs of this process's replica (:class:`service.cluster.replica.
    Replica` is one), and nothing more."""

    replica_id: str
    z: zenoh.Session  # its Zenoh client session, to the router
    isolated: bool  # cut off from the router: it answers 503, forwards nothing

    def members(self) -> frozenset[str]: ...  # the live replicas of its view

    def is_local(self, sid: str) -> bool: ...  # this replica owns the session

    def taking(self, sid: str) -> bool: ...  # it owns it and is loading it now

    def holds(self, sid: str) -> bool: ...  # the session is open here

    async def hold_if_known(self, sid: str) -> bool: ...  # a record of it: take it, True

    def forwarded(self) -> None: ...  # count one request answered by another replica


def _answering(scope: Scope) -> Answering | None:
    """This replica's :class:`Answering`, which runs a request through its own app."""
    return getattr(scope["app"].state, "answering", None)


class Forwarding:
    """ASGI middleware (see the module docstring); inert until the app has a replica."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        replica = getattr(scope["app"].state, "replica", None) if scope["type"] == "http" \
            else None
        sid = path_session(scope) if replica is not None else None
        collection = replica is not None and scope["path"].rstrip("/") == "/sessions"
        if sid is not None:
            await self.route(replica, sid, scope, receive, send)
        elif collection and scope["method"] == "POST":
            await self.create(replica, scope, receive, send)
        elif collection and scope["method"] == "GET" and \
                not any(k == FORWARDED for k, _ in scope["headers"]):
            await self.list_all(replica, scope, receive, send)
        else:
            await self.app(scope, receive, send)

    async def list_all(self, replica: Replica, scope: Scope, receive: Receive,
                       send: Send) -> None:
        """``GET /sessions``: the caller's sessions on every replica of the view (each asked
        as a forwarded request, so each lists its own in the caller's scope), merged and
        sorted; ``503`` if one does not answer (a partial list would mislead)."""
        try:
            authorize(scope, scope["app"].state.access, Role.reader)
        except EvapError:  # the app answers the error, as any replica would
            await self.app(scope, receive, send)
            return
        if replica.isolated or _answering(scope) is None:
            await _retry_later(send, "this replica has lost its Zenoh router: retry in 1 s "
                                     "(at another replica)")
            return
        request = {**_request(replica, scope, b""), "path": "/sessions", "query": ""}
        members = sorted(replica.members())

        async def ask(rid: str) -> tuple[int, bytes] | None:  # (status, body)
            if rid == replica.replica_id:
                status, _, body = await _answering(scope).run(request)
                return status, body
            answer = await self._ask(replica.z, rid, json.dumps(request))
            return None if answer is None else (answer["status"],
                                                base64.b64decode(answer["body"]))

        ids: set[str] = set()
        for rid, answer in zip(members, await asyncio.gather(*map(ask, members)), strict=True):
            if answer is None or answer[0] != 200:
                await _retry_later(send, f"replica {rid} did not list its sessions: retry in 1 s")
                return
            ids.update(json.loads(answer[1])["sessions"])
        await send_json(send, 200, {"sessions": sorted(ids)})

    async def create(self, replica: Replica, scope: Scope, receive: Receive,
                     send: Send) -> None:
        """``POST /sessions``: with a ``session_id``, where that session will live (forwarded
        like any request of it); without one, here, under an id this replica owns."""
        body = await read_body(receive)
        if body is None:
            return
        try:
            obj = json.loads(body) if body.strip() else {}
        except ValueError:
            obj = None  # the app answers the malformed body
        if isinstance(obj, dict) and obj.get("session_id") is None:
            obj["session_id"] = _local_id(replica, scope)
            body = json.dumps(obj).encode()
            scope = {**scope, "headers": [(k, v) for k, v in scope["headers"]
                                          if k != b"content-length"]
                     + [(b"content-length", str(len(body)).encode())]}
        if isinstance(obj, dict) and isinstance(obj.get("session_id"), str):
            await self.route(replica, obj["session_id"], scope, _replay(body), send,
                             creating=True)
        else:
            await self.app(scope, _replay(body), send)

    async def route(self, replica: Replica, sid: str, scope: Scope, receive: Receive,
                    send: Send, creating: bool = False) -> None:
        """The one decision: answer here, ask to retry, or forward to the owner."""
        role = Role.reader if scope["method"] in ("GET", "HEAD") else Role.writer
        try:
            who = authorize(scope, scope["app"].state.access, role)
        except EvapError:  # the app answers the error, as any replica would
            await self.app(scope, receive, send)
            return
        full = namespaced(who.scope, sid) if who.scope else sid
        if replica.taking(full):
            await _retry_later(send, f"session {full!r} is being taken over by this replica: "
                                     "retry in 1 s")
            return
        if replica.isolated:
            await _retry_later(send, "this replica has lost its Zenoh router: retry in 1 s "
                                     "(at another replica)")
            return
        placement = replica
        if placement.is_local(full):
            # Ours, not open here, but stored or held elsewhere: it is coming (a take-over).
            if not creating and not replica.holds(full) \
                    and await replica.hold_if_known(full):
                await _retry_later(send, f"session {full!r} is being taken over by this "
                                         "replica: retry in 1 s")
                return
            await self.app(scope, receive, send)
            return
        if any(k == FORWARDED for k, _ in scope["headers"]):
            await _retry_later(send, f"session {full!r} is moving between replicas: retry in "
                                     "1 s")
            return
        body = await read_body(receive)
        if body is None:
            return
        to = placement.owner(full)
        request = _request(replica, scope, body)
        if is_event_stream(scope):
            await self._relay(replica, scope, receive, send, to, full, request)
            return
        answer = await self._ask(replica.z, to, json.dumps(request))
        if answer is None:
            await _retry_later(send, f"the owner of session {full!r}, replica {to}, did not "
                                     "answer: retry in 1 s")
            return
        replica.forwarded()
        await _send(send, answer["status"],
                    [(k.encode("latin-1"), v.encode("latin-1")) for k, v in answer["headers"]],
                    base64.b64decode(answer["body"]))

    async def _relay(self, replica: Replica, scope: Scope, receive: Receive, send: Send,
                     to: str, full: str, request: dict) -> None:
        """An event stream of replica ``to``'s session, relayed (:mod:`.streams`): counted
        here as a reader; the owner's answer as is if it is not a stream."""
        state = scope["app"].state
        stream = RelayedStream(full, to, state.settings.events_queue,
                               state.metrics.events_dropped)
        try:
            state.events.open_relayed(stream)
        except TooManyReadersError as exc:
            await send_json(send, exc.status, error_body(exc.kind, exc.detail))
            return
        try:
            async with stream.listening(replica.z, replica.replica_id) as key:
                answer = await self._ask(replica.z, to, json.dumps({**request, "stream": key}))
                if answer is None:
                    await _retry_later(send, f"the owner of session {full!r}, replica {to}, "
                                             "did not answer: retry in 1 s")
                    return
                replica.forwarded()
                headers = [(k.encode("latin-1"), v.encode("latin-1"))
                           for k, v in answer["headers"]]
                if not answer.get("stream"):
                    await _send(send, answer["status"], headers,
                                base64.b64decode(answer["body"]))
                    return
                await send({"type": "http.response.start", "status": answer["status"],
                            "headers": headers})
                await stream.relay(send, receive, lambda: not replica.isolated and
                                   to in replica.members())
        finally:
            state.events.close_relayed(stream)

    @staticmethod
    async def _ask(z: zenoh.Session, to: str, payload: str) -> dict | None:
        """The owner's answer, or None (no answer in time, or a broken one).

        Not a blocking get in a worker thread: the loop's default pool has min(32, cores + 4)
        threads, and with replicas forwarding to each other every thread of each could wait
        on an answer that needs a thread of the other (to send its reply): a deadlock until
        the timeout (16 concurrent forwarded requests on 2 cores hung for 10 s and more,
        measured by ``benchmarks.cluster``). The reply and the query's end arrive as Zenoh
        callbacks instead, handed to the loop.
        """
        loop = asyncio.get_running_loop()
        done: asyncio.Future = loop.create_future()

        def settle(value: bytes | None) -> None:
            if not done.done():
                done.set_result(value)

        def on_reply(reply) -> None:  # a Zenoh thread
            if reply.ok is not None:
                with contextlib.suppress(RuntimeError):  # the loop is closed
                    loop.call_soon_threadsafe(settle, reply.ok.payload.to_bytes())

        def on_end() -> None:  # a Zenoh thread: no (more) replies
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(settle, None)

        z.get(http_key(to), zenoh.handlers.Callback(on_reply, on_end), payload=payload,
              timeout=TIMEOUT_S)
        try:
            raw = await asyncio.wait_for(done, TIMEOUT_S + 1.0)
        except TimeoutError:
            return None
        if raw is None:
            return None
        try:
            answer = json.loads(raw)
            return answer if {"status", "headers", "body"} <= set(answer) else None
        except (ValueError, TypeError):
            return None


class Answering:
    """The owner's side: the queryable ``evap/@replicas/<id>/http`` that runs a forwarded
    request through this replica's app."""

    def __init__(self, app: ASGIApp, z: zenoh.Session, replica_id: str):
        self.app = app
        self.z, self.replica_id = z, replica_id
        self._queryable = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sender = Sender()  # the puts of the event streams relayed from here
        self._streams: set[OwnerStream] = set()

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._queryable = self.z.declare_queryable(http_key(self.replica_id), self._on_query)

    def close(self) -> None:
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None
        for stream in self._streams:
            stream.stop.set()
        self._sender.close()

    def _on_query(self, query: zenoh.Query) -> None:
        """Zenoh thread: hand the query to the loop; the reply is sent from there."""
        with contextlib.suppress(RuntimeError):  # the loop is closed: shutting down
            asyncio.run_coroutine_threadsafe(self._answer(query), self._loop)

    async def _answer(self, query: zenoh.Query) -> None:
        try:
            req = json.loads(query.payload.to_bytes())
            if req.get("stream") is not None:
                answer = await self._stream(query, req)
                if answer is None:
                    return  # streamed: replied when it started
                status, headers, body = answer
            else:
                status, headers, body = await self.run(req)
            out = {"status": status, "headers": headers,
                   "body": base64.b64encode(body).decode()}
        except Exception as exc:  # a malformed query: answered, never a crash
            log.warning("a forwarded request could not be answered: %r", exc)
            out = {"status": 400, "headers": [["content-type", "application/json"]],
                   "body": base64.b64encode(json.dumps(
                       {"error": "invalid_input",
                        "detail": "malformed forwarded request"}).encode()).decode()}
        # On the loop: a reply is queued by Zenoh, not sent while we wait; a worker thread per
        # reply would compete for the pool with everything else the loop hands to threads.
        query.reply(query.key_expr, json.dumps(out))
        del query  # its end (the "final" message) goes when the last reference does

    async def _stream(self, query: zenoh.Query, req: dict
                      ) -> tuple[int, list[list[str]], bytes] | None:
        """A request whose answer may be an event stream for the relay's stream key
        (:mod:`.streams`): None once a stream ended (the query was replied at its start),
        the answer otherwise."""
        key = check_stream_key(req["stream"], req["from"])
        owner = OwnerStream(self.z, key, self._sender)

        def started(status: int, headers: list[list[str]]) -> None:
            with contextlib.suppress(Exception):  # the relay gave up waiting: its token goes
                query.reply(query.key_expr, json.dumps(
                    {"status": status, "headers": headers, "body": "", "stream": True}))
                query.drop()  # the querier's get ends now, not when the stream does

        self._streams.add(owner)
        try:
            return await owner.run(self.app, self._scope(req), base64.b64decode(req["body"]),
                                   started)
        finally:
            self._streams.discard(owner)

    @staticmethod
    def _scope(req: dict) -> Scope:
        headers = [(k.encode("latin-1").lower(), v.encode("latin-1"))
                   for k, v in req["headers"]]
        headers.append((FORWARDED, req["from"].encode("latin-1")))
        client = tuple(req["client"]) if req.get("client") else None
        return {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1",
                "method": req["method"], "scheme": "http", "path": req["path"],
                "raw_path": req["path"].encode(), "root_path": "",
                "query_string": req["query"].encode("latin-1"), "headers": headers,
                "client": client, "server": ("127.0.0.1", 0)}

    async def run(self, req: dict) -> tuple[int, list[list[str]], bytes]:
        """A forwarded request ``req`` through this replica's app: its whole answer."""
        scope = self._scope(req)
        body = base64.b64decode(req["body"])
        sent = False
        status, out_headers, chunks = 500, [], []

        async def receive():
            nonlocal sent
            if sent:
                await asyncio.Event().wait()  # no disconnect: the answer is collected whole
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}

        async def send(message):
            nonlocal status, out_headers
            if message["type"] == "http.response.start":
                status = message["status"]
                out_headers = [[k.decode("latin-1"), v.decode("latin-1")]
                               for k, v in message.get("headers", [])]
            elif message["type"] == "http.response.body":
                chunks.append(message.get("body", b""))

        await self.app(scope, receive, send)
        return status, out_headers, b"".join(chunks)
