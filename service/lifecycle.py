"""Stopping and reloading a running service: the drain on SIGTERM/SIGINT, SIGHUP.

Drain (:meth:`Lifecycle.drain`), within ``EVAP_DRAIN_S``: intake stops (REST sample posts and
session creation answer 503 with ``Retry-After``, :class:`service.core.intake.Intake`; the Zenoh
sample subscriber is undeclared and what its inbox holds is queued), everything queued is
applied and its estimates published, then the server is told to exit; the app's shutdown
writes the final snapshot of every session. The signal handlers are chained in front of the
server's own (uvicorn's, installed with ``signal.signal`` while it serves): the first signal
starts the drain and passes the signal on once it is done; a second one passes at once.

SIGHUP runs the registered reloads (:meth:`Lifecycle.on_hup`), e.g. the model swap that
re-reads ``EVAP_MODEL``. This module imports the core only (no web framework, no Zenoh).
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from service.core.exit_signals import chain_exit_signals

if TYPE_CHECKING:
    from service.core.sessions import SessionStore
    from service.settings import Settings
    from service.zenoh.bridge import ZenohBridge

log = logging.getLogger("evap.lifecycle")

QUIESCE_SHARE = 0.6  # of EVAP_DRAIN_S for applying what is queued ...
FLUSH_SHARE = 0.2  # ... and for publishing it; the rest is the final snapshot's


class Lifecycle:
    def __init__(self, settings: Settings, store: SessionStore, bridge: ZenohBridge | None):
        self.settings = settings
        self.store = store
        self.bridge = bridge
        self._drain: asyncio.Task | None = None
        self._hup: list[Callable[[], object]] = []
        self._tasks: set[asyncio.Task] = set()
        self._signalled = False
        self._hup_installed = False

    @property
    def draining(self) -> bool:
        return self._drain is not None

    async def drain(self) -> bool:
        """Stop intake, apply and publish what is queued; True if all of it was in time.
        Idempotent: a second call waits for the first drain."""
        if self._drain is None:
            self._drain = asyncio.get_running_loop().create_task(self._run_drain())
        return await asyncio.shield(self._drain)

    async def _run_drain(self) -> bool:
        t0 = time.monotonic()
        budget = self.settings.drain_s
        self.store.intake.close(math.ceil(budget) + 1)
        if self.bridge is not None:
            await self.bridge.stop_intake()
        applied = await self.store.quiesce(QUIESCE_SHARE * budget)
        published = True
        if self.bridge is not None:
            left = (QUIESCE_SHARE + FLUSH_SHARE) * budget - (time.monotonic() - t0)
            published = await self.bridge.flush(max(0.1, left))
        took = time.monotonic() - t0
        if applied and published:
            log.info("drained in %.3f s: every queued sample applied and published", took)
        else:
            log.error("drain incomplete after %.3f s (EVAP_DRAIN_S=%g): %s", took, budget,
                      "samples still queued" if not applied else "publications still queued")
        return applied and published

    # --- signals -------------------------------------------------------------------------
    def install_signals(self, loop: asyncio.AbstractEventLoop) -> None:
        """Chain the drain in front of the server's SIGINT/SIGTERM handlers; SIGHUP runs the
        reloads. Only from the main thread (where signal handlers live); else nothing."""
        if threading.current_thread() is not threading.main_thread():
            return

        def make_handler(previous):
            def handler(signum, frame):
                if self._signalled:  # a second signal: the server's handler now
                    previous(signum, frame)
                    return
                self._signalled = True
                # From a signal handler only call_soon_threadsafe is safe (the loop's pipe).
                loop.call_soon_threadsafe(self._drain_then, previous, signum, frame)
            return handler

        chain_exit_signals(make_handler)
        loop.add_signal_handler(signal.SIGHUP, self._on_sighup)
        self._hup_installed = True

    def uninstall_signals(self, loop: asyncio.AbstractEventLoop) -> None:
        """Stop handling SIGHUP (the server restores its own SIGINT/SIGTERM handlers)."""
        if self._hup_installed:
            loop.remove_signal_handler(signal.SIGHUP)
            self._hup_installed = False

    def _drain_then(self, previous, signum, frame) -> None:
        log.info("signal %s: draining (EVAP_DRAIN_S=%g)", signal.Signals(signum).name,
                 self.settings.drain_s)
        task = asyncio.get_running_loop().create_task(self.drain())
        task.add_done_callback(lambda _: previous(signum, frame))
        self._tasks.add(task)

    def on_hup(self, fn: Callable[[], object]) -> None:
        """Run ``fn`` (a function, or a coroutine function) on every SIGHUP."""
        self._hup.append(fn)

    def _on_sighup(self) -> None:
        log.info("SIGHUP: %d reloads", len(self._hup))
        for fn in self._hup:
            try:
                out = fn()
            except Exception:
                log.exception("SIGHUP reload %r failed", fn)
                continue
            if inspect.isawaitable(out):
                task = asyncio.ensure_future(out)
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)
