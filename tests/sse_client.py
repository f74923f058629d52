"""A test reader of a server-sent-event stream over a plain socket: HTTP/1.1 and the event
wire format parsed here, independently of the service's code, into a queue of events.

A raw socket, not an HTTP library, so a test controls the connection: ``close()`` shuts it
down at once (the server sees the client go away), ``SSEReader(..., read=False)`` connects,
reads the headers and then never reads again (a stalled client), and ``rcvbuf`` keeps the
kernel's receive buffer small so a stalled client's window fills quickly; ``headers`` are
sent with the request (an ``Authorization``).
"""

from __future__ import annotations

import contextlib
import json
import queue
import socket
import threading
from dataclasses import dataclass
from urllib.parse import urlsplit

from conftest import take


@dataclass
class Event:
    event: str  # "message" unless the stream named it
    data: dict
    id: str | None


class SSEReader:
    """``GET url``; ``status`` and ``headers`` once they arrived, events on ``events``,
    ``ended`` set once the server closed the stream."""

    def __init__(self, url: str, read: bool = True, rcvbuf: int | None = None,
                 headers: dict[str, str] | None = None):
        parts = urlsplit(url)
        self.url = url
        self.events: queue.Queue[Event] = queue.Queue()
        self.ended = threading.Event()
        self.status: int | None = None
        self.headers: dict[str, str] = {}
        self.body = b""  # the body of a non-streaming answer (an error)
        self.sock = socket.socket()
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(30.0)
        self.sock.connect((parts.hostname, parts.port))
        path = parts.path + (f"?{parts.query}" if parts.query else "")
        extra = "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())
        self.sock.sendall(f"GET {path} HTTP/1.1\r\nHost: {parts.netloc}\r\n"
                          f"Accept: text/event-stream\r\n{extra}\r\n".encode())
        self._buf = b""
        self._read_headers()
        self.sock.settimeout(None)
        if read:
            self.resume()

    def resume(self) -> None:
        """Start reading (a reader made with ``read=False``)."""
        threading.Thread(target=self._run, daemon=True).start()

    # --- HTTP/1.1 ---------------------------------------------------------------------------
    def _recv(self) -> bytes:
        data = self.sock.recv(65536)
        if not data:
            raise EOFError
        return data

    def _until(self, sep: bytes) -> bytes:
        while sep not in self._buf:
            self._buf += self._recv()
        head, _, self._buf = self._buf.partition(sep)
        return head

    def _exactly(self, n: int) -> bytes:
        while len(self._buf) < n:
            self._buf += self._recv()
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _read_headers(self) -> None:
        lines = self._until(b"\r\n\r\n").decode().split("\r\n")
        self.status = int(lines[0].split()[1])
        for line in lines[1:]:
            name, _, value = line.partition(":")
            self.headers[name.strip().lower()] = value.strip()
        if "content-length" in self.headers:  # not a stream: an error answer
            self.body = self._exactly(int(self.headers["content-length"]))
            self.ended.set()

    def _chunks(self):
        while True:
            size = int(self._until(b"\r\n").split(b";")[0], 16)
            if size == 0:
                return
            yield self._exactly(size)
            self._exactly(2)  # the CRLF after each chunk

    # --- the event stream ---------------------------------------------------------------------
    def _run(self) -> None:
        text, fields = "", {}
        try:
            for chunk in self._chunks():
                text += chunk.decode()
                *lines, text = text.split("\n")
                for line in lines:
                    if line == "":
                        if "data" in fields:
                            self.events.put(Event(fields.get("event", "message"),
                                                  json.loads(fields["data"]), fields.get("id")))
                        fields = {}
                    elif not line.startswith(":"):
                        name, _, value = line.partition(":")
                        fields[name] = value[1:] if value.startswith(" ") else value
        except (OSError, EOFError, ValueError):
            pass  # closed by close(), or by the server
        finally:
            self.ended.set()

    def take(self, n: int, timeout: float = 60.0, kind: str | None = "message") -> list[Event]:
        """The next ``n`` events of ``kind`` (None: of any kind); others are skipped."""
        return take(self.events, n, lambda e: kind is None or e.event == kind, timeout,
                    f"events from {self.url}")

    def close(self) -> None:
        """Shut the connection down now (the reading thread ends)."""
        with contextlib.suppress(OSError):  # already closed by the server
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()
