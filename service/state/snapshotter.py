"""Snapshots of the sessions: the changed ones every ``EVAP_SNAPSHOT_S``, all of them at a
graceful stop; and the store opened (and read back) at start.

A session's state is copied on the event loop (its record, :meth:`Session.record`) while no
round holds it: a session in a round is copied right after that round's results are applied
(:meth:`MicroBatcher.after_round`), so its filter, ``k`` and ring always agree. The copies are
taken ``CHUNK`` sessions at a time, letting other work run between chunks; encoding and the
write happen in the one state thread, never on the event loop. A write that fails (disk full,
read-only) is logged, counted in ``evap_snapshot_failures_total`` and retried at the next
period (the sessions stay due); the service keeps serving.

Sessions deleted or evicted lose their record at the next write; the sessions closed by a
shutdown keep theirs.
"""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

from service.state.store import Opened, StateStore

if TYPE_CHECKING:
    from service.core.metrics import Metrics
    from service.core.session import Session
    from service.core.sessions import SessionStore

log = logging.getLogger("evap.state")

CHUNK = 16  # sessions copied between two turns of the event loop (about 0.25 ms of copying)
AFTER_ROUND_TIMEOUT_S = 5.0  # how long a copy waits for a round that holds its session


class Snapshotter:
    def __init__(self, store: StateStore, sessions: SessionStore, metrics: Metrics,
                 period_s: float):
        self.store = store
        self.sessions = sessions
        self.metrics = metrics
        self.period_s = period_s
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="evap-state")
        self._saved: dict[Session, int] = {}  # session -> its version in the store
        self._deleted: set[str] = set()  # ids whose records go at the next write
        self._lock = asyncio.Lock()  # one round at a time
        self._task: asyncio.Task | None = None
        self.last_error: str | None = None
        self.last_written_at: float | None = None
        self._failing = False
        self.clean_start: bool | None = None
        sessions.close_listeners.append(self._closed)

    async def _in_thread(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self._thread, fn, *args)

    async def open(self, load: bool = True) -> Opened:
        """Open the store; ``load=False`` (a replica, whose sessions come by take-overs):
        check it only (a Redis store)."""
        opened = await self._in_thread(self.store.open) if load else \
            await self._in_thread(self.store.open, False)
        self.clean_start = opened.clean
        return opened

    def mark_saved(self, sessions: list[Session]) -> None:
        """These sessions are in the store as they are now (just restored)."""
        for s in sessions:
            self._saved[s] = s.version

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._every_period())

    async def _every_period(self) -> None:
        while True:
            await asyncio.sleep(self.period_s)
            try:
                await self.snapshot()
            except Exception:  # the loop goes on: a failed round is retried next period
                log.exception("snapshot round failed")

    def _closed(self, s: Session) -> None:
        self._saved.pop(s, None)
        if not self.sessions.closing and not s.handed_over:
            self._deleted.add(s.id)

    async def snapshot(self, everything: bool = False, clean: bool = False,
                       only: set[str] | None = None) -> int:
        """One round: copy the due sessions (changed since their last write; ``everything``:
        all; ``only``: these ids, changed or not), write them and the deletions in one
        transaction. Returns the sessions written (0 if the write failed)."""
        async with self._lock:
            t0 = time.perf_counter()
            records, versions = await self._copy(everything, only)
            deleted = sorted(self._deleted)
            self._deleted.clear()
            t_copy = time.perf_counter() - t0
            try:
                await self._in_thread(self.store.write, records, deleted, clean)
            except Exception as exc:
                self._deleted.update(deleted)
                self.metrics.snapshot_failures.inc()
                self.last_error = f"{type(exc).__name__}: {exc}"
                # Logged when it starts failing and once it works again, not every period.
                if not self._failing:
                    log.error("snapshot of %d sessions to %s failed (%s); the sessions stay "
                              "due and the write is retried every %g s",
                              len(records), self.store.description, self.last_error,
                              self.period_s)
                self._failing = True
                return 0
            if self._failing:
                log.warning("snapshots to %s work again", self.store.description)
            self._failing, self.last_error = False, None
            for s, v in versions:
                if not s.closed:
                    self._saved[s] = v
            self.last_written_at = time.time()
            self.metrics.snapshot_sessions.inc(len(records))
            self.metrics.snapshot_seconds.observe(time.perf_counter() - t0)
            self.metrics.snapshot_copy_seconds.observe(t_copy)
            return len(records)

    async def _copy(self, everything: bool, only: set[str] | None = None):
        due = [s for s in list(self.sessions.values())
               if s.filter is not None and not s.closed
               and (s.id in only if only is not None
                    else everything or self._saved.get(s) != s.version)]
        records, versions, held = [], [], {}
        now = time.time()
        for i, s in enumerate(due):
            if s.closed:
                continue
            if s.queue.busy:  # in a round: copied right after it
                held.setdefault(s.backend.key, []).append(s)
            else:
                records.append(s.record(now))
                versions.append((s, s.version))
            if i % CHUNK == CHUNK - 1:
                await asyncio.sleep(0)
        for key, sessions in held.items():
            done = asyncio.get_running_loop().create_future()

            def copy(sessions=sessions, done=done):
                if done.done():  # given up on (timed out)
                    return
                t = time.time()
                for s in sessions:
                    if not s.closed and s.filter is not None:
                        records.append(s.record(t))
                        versions.append((s, s.version))
                done.set_result(None)

            self.sessions.batchers[key].after_round(copy)
            try:
                await asyncio.wait_for(asyncio.shield(done), AFTER_ROUND_TIMEOUT_S)
            except TimeoutError:  # the batcher stopped: those stay due
                done.cancel()
                log.warning("%d %s %s sessions not copied: their round did not end",
                            len(sessions), *key)
        return records, versions

    async def close(self, clean: bool) -> None:
        """The last round (all sessions, ``clean``: the stop was graceful), then close."""
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        n = await self.snapshot(everything=True, clean=clean)
        if self.last_error is None:
            log.info("state: %d sessions written to %s (%s)", n, self.store.description,
                     "clean stop" if clean else "not drained")
        else:
            log.error("state: the last snapshot to %s failed (%s): a restart restores the "
                      "previous one", self.store.description, self.last_error)
        await self._in_thread(self.store.close)
        self._thread.shutdown(wait=True)
