"""Bounded requests: no body is read past its route's limit, or for longer than a deadline.

An ASGI middleware, the outermost of the app's own (in front of forwarding, the fast path
and every route, the dashboard's login included), so that one oversized request costs the
service what a legal one costs, not what the client chose to send:

- a ``Content-Length`` over the limit is refused at once (413 ``body_too_large``, the limit
  named) without reading a byte of the body;
- a chunked or lying body is counted as it is read and refused at the limit, the rest never
  read (the connection is closed after the answer);
- a body that has not arrived whole ``EVAP_BODY_TIMEOUT_S`` after the request began is
  refused (408 ``body_timeout``): a client that trickles its body holds nothing for long.

The limit of ``POST /sessions/{id}/samples`` is ``EVAP_MAX_BODY_BYTES`` (default 1 MiB: a
batch of the default ``EVAP_MAX_BATCH_SAMPLES`` = 1000 samples written with full float
precision is about 75 kB); every other route takes at most :data:`SMALL_BODY`. Once the body
is in, ``receive`` passes through untouched (an event stream waits on it for the client to go).
"""

from __future__ import annotations

import asyncio

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.core.errors import BodyTimeoutError, BodyTooLargeError, EvapError, error_body
from service.http.asgi import send_json
from service.settings import Settings

SMALL_BODY = 64 * 1024  # session creation, the dashboard's login, the admin's model path


def limit_of(scope: Scope, max_body_bytes: int) -> int:
    """The largest body the request's route takes [bytes]."""
    path: str = scope["path"]
    if scope["method"] == "POST" and path.startswith("/sessions/") and path.endswith("/samples"):
        return max_body_bytes
    return min(SMALL_BODY, max_body_bytes)


def content_length(scope: Scope) -> int | None:
    for name, value in scope["headers"]:
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


def too_large(limit: int) -> BodyTooLargeError:
    return BodyTooLargeError(f"the request body is larger than this route's limit of {limit} "
                             "bytes (EVAP_MAX_BODY_BYTES for samples): send fewer samples per "
                             "request")


class BodyLimit:
    """ASGI middleware (see the module docstring)."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        settings: Settings | None = getattr(scope["app"].state, "settings", None)
        if settings is None:  # not started yet: the app answers (503 from its routes)
            await self.app(scope, receive, send)
            return
        limit = limit_of(scope, settings.max_body_bytes)
        length = content_length(scope)
        if length is not None and length > limit:
            await self._refuse(scope, send, too_large(limit))
            return
        loop = asyncio.get_running_loop()
        deadline = loop.time() + settings.body_timeout_s
        seen, done, started = 0, False, False

        async def bounded() -> Message:
            nonlocal seen, done
            if done:
                return await receive()
            # asyncio.timeout_at, not wait_for: wait_for runs receive() as a task of its own,
            # a task and a loop turn per request although the body is there already
            try:
                async with asyncio.timeout_at(deadline):
                    message = await receive()
            except TimeoutError:
                raise BodyTimeoutError(
                    f"the request body did not arrive whole within {settings.body_timeout_s:g} "
                    "s (EVAP_BODY_TIMEOUT_S)") from None
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise too_large(limit)
                done = not message.get("more_body", False)
            else:
                done = True  # the client went away
            return message

        async def tracked(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, bounded, tracked)
        except (BodyTooLargeError, BodyTimeoutError) as exc:  # where no handler answered it
            if not started:
                await self._refuse(scope, send, exc)

    @staticmethod
    async def _refuse(scope: Scope, send: Send, exc: EvapError) -> None:
        metrics = getattr(scope["app"].state, "metrics", None)
        if metrics is not None:
            metrics.errors.labels(kind=exc.kind, transport="http").inc()
        await send_json(send, exc.status, error_body(exc.kind, exc.detail), exc.headers)
