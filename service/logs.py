"""The service's own log lines: every ``evap.*`` logger at ``EVAP_LOG_LEVEL``, one line each,
as text or as JSON (``EVAP_LOG_FORMAT``).

uvicorn configures its own loggers only (``uvicorn``, ``uvicorn.error``, ``uvicorn.access``).
Without a handler of ours, the service's events (what was loaded, restores, drains, model
swaps, evictions, handoffs) reach Python's last-resort handler, which drops everything below
WARNING. A ``--log-config`` (or a program embedding the app) that gives the root logger or
``evap`` a handler, or ``evap`` a level, has decided already: it is left exactly as it is.

JSON lines (``{"time", "level", "logger", "message"}``, and ``"exception"`` with a
traceback) are for log shippers; with them uvicorn's own default handlers write JSON too, so
that every line on stderr is one object.
"""

from __future__ import annotations

import datetime
import json
import logging
import sys

_MARK = "_evap_handler"  # set on the handler this module installs (re-configuring replaces it)
TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class JsonFormatter(logging.Formatter):
    """One JSON object per record, on one line (newlines in a message or traceback are
    escaped by JSON)."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "time": datetime.datetime.fromtimestamp(record.created, datetime.UTC)
            .isoformat(timespec="milliseconds").replace("+00:00", "Z"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        elif record.exc_text:
            out["exception"] = record.exc_text
        return json.dumps(out, ensure_ascii=False)


def stderr_handler(fmt: str = "text") -> logging.Handler:
    """A stderr handler writing ``fmt`` lines: ``text`` (:data:`TEXT_FORMAT`) or ``json``."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    return handler


def configured_elsewhere() -> bool:
    """Whether logging of ``evap.*`` was set up by someone else (a ``--log-config``, a host
    program, pytest): the root logger or ``evap`` has a handler, or ``evap`` a level."""
    root, evap = logging.getLogger(), logging.getLogger("evap")
    ours = [h for h in evap.handlers if getattr(h, _MARK, False)]
    if ours:
        return False
    return bool(root.handlers or evap.handlers or evap.level != logging.NOTSET)


def configure(level: str = "info", fmt: str = "text") -> bool:
    """Give ``evap`` a stderr handler at ``level`` in ``fmt`` (``text`` or ``json``) unless
    logging was configured elsewhere; True if it did. Idempotent: a second call replaces the
    first one's handler."""
    if configured_elsewhere():
        return False
    evap = logging.getLogger("evap")
    for h in [h for h in evap.handlers if getattr(h, _MARK, False)]:
        evap.removeHandler(h)
    handler = stderr_handler(fmt)
    setattr(handler, _MARK, True)
    evap.addHandler(handler)
    evap.setLevel(level.upper())
    if fmt == "json":
        _uvicorn_defaults_to_json()
    return True


def _uvicorn_defaults_to_json() -> None:
    """uvicorn's default handlers (its own formatter classes) write JSON too; handlers of a
    user's ``--log-config`` keep their formatters."""
    try:
        from uvicorn.logging import ColourizedFormatter
    except ImportError:  # the app served by another server
        return
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        for h in logging.getLogger(name).handlers:
            if isinstance(h.formatter, ColourizedFormatter):
                h.setFormatter(JsonFormatter())
