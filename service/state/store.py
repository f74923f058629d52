"""The state store interface: what every store implements (records in, records out).

A store keeps one record per session and a little about the file itself (its schema version,
whether the last process that wrote it stopped cleanly). Every method blocks: callers run
them in the state thread (:mod:`service.state.snapshotter`), never on the event loop. An
implementation is one class: :class:`service.state.sqlite.SQLiteStore` today; a shared store
for replicas (:class:`service.state.redis.RedisStore`, SPEC 9) implements the same
methods, and a handoff's (claim, load) beside them.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, TypeVar

from service.core.record import SessionRecord

T = TypeVar("T")
PAUSE_S = 0.0001  # the state thread's pause after each record it encodes [s]


def paced(records: Iterable[T]) -> Iterator[T]:
    """``records``, with a short sleep after each: what a store's ``write`` loops over while
    it splits and encodes records in the state thread.

    That work is Python and holds the GIL. The event loop releases the GIL at every socket
    call and then waits up to the interpreter's switch interval (5 ms) to get it back, once
    per call (the GIL's convoy effect), so a round of 1000 records made a few requests wait
    for dozens of such turns: HTTP p99 65-72 ms with snapshots against 26 ms without
    (``python -m benchmarks.state``). Sleeping hands the GIL back each time, at about 0.1 ms
    a record in the round's length (``evap_snapshot_seconds``), nothing on the loop's."""
    for r in records:
        yield r
        time.sleep(PAUSE_S)


class StateFileError(RuntimeError):
    """The state cannot be opened or read back: the start stops with this message (it names
    the file and what to do); nothing is discarded unless ``EVAP_STATE_RESET=1``."""


@dataclass
class Opened:
    """What a store held when it was opened."""

    records: list[SessionRecord]
    clean: bool  # the last process that wrote it stopped cleanly (drained, snapshotted all)
    closed_at: float | None  # when it did (Unix time)
    moved_aside: Path | None = None  # EVAP_STATE_RESET=1 moved an unreadable file here
    notes: list[str] = field(default_factory=list)


class StateStore(Protocol):
    description: str  # what to name in messages: the file, the URL

    def open(self) -> Opened:
        """Check the store (readable, a schema this service knows), read every record, and
        mark it as in use (not clean) until :meth:`write` says ``clean=True``;
        :class:`StateFileError` saying what is wrong and what to do."""
        ...

    def write(self, records: list[SessionRecord], deleted: list[str],
              clean: bool = False) -> None:
        """In one transaction: forget ``deleted``, then replace ``records``; with ``clean``
        also record that the process stops cleanly now. Raises on failure (nothing written)."""
        ...

    def close(self) -> None: ...
