"""Running code of the service's own when SIGINT or SIGTERM arrives, before the server's
handler: the handler is chained, never replaced.

uvicorn installs its SIGINT/SIGTERM handlers with ``signal.signal`` while it serves and
restores its predecessors itself on exit; a handler put in front of it here gets the
previous one and decides when to call it. Plain ``signal``: imports nothing of the service.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable

Handler = Callable[[int, object], object]


def chain_exit_signals(make_handler: Callable[[Handler], Handler]) -> None:
    """For SIGINT and SIGTERM: install ``make_handler(previous)`` in front of the current
    handler (skipped where that is not a function: default or ignored). Only from the main
    thread, where signal handlers live; elsewhere (an app in a test thread) nothing."""
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous = signal.getsignal(sig)
        if callable(previous):
            signal.signal(sig, make_handler(previous))
