"""Plain ASGI functions for the answers given below FastAPI (the sample fast path, a replica's
forwarding): read a request body, send a JSON answer."""

from __future__ import annotations

import json

from starlette.types import Receive, Send

_HEADERS = [(b"content-type", b"application/json")]


async def read_body(receive: Receive) -> bytes | None:
    """The whole request body, or None if the client went away first."""
    chunks = []
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return None
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return chunks[0] if len(chunks) == 1 else b"".join(chunks)


async def send_json(send: Send, status: int, payload: dict,
                    headers: dict[str, str] | None = None) -> None:
    """Answer ``payload`` as compact JSON with ``status`` (and ``headers``)."""
    body = json.dumps(payload, ensure_ascii=False, allow_nan=False,
                      separators=(",", ":")).encode()
    extra = [(k.lower().encode(), v.encode()) for k, v in headers.items()] if headers else []
    await send({"type": "http.response.start", "status": status,
                "headers": [*_HEADERS, (b"content-length", str(len(body)).encode()), *extra]})
    await send({"type": "http.response.body", "body": body})
