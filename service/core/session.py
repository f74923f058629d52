"""One session's state: its backend (of its class) and filter, its queue, its samples.

A :class:`Session` holds its backend and parameters, its filter (opened in the backend's
worker thread), the FIFO of queued sample jobs, the sample counter ``k`` (index of the last
applied sample, -1 before the first), the last estimate, a ring buffer of the last ``n_ctx``
samples with their estimates (:class:`Ring`: what the dashboard plots), its sample rate
(:class:`RateMeter`), the count of its samples outside the model's input support
(``meta_filter``), and its creation and last-seen times. Only the event loop touches a
session; only the backend's single worker thread touches its filter.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from filters.base import Estimate
from service.core.backends import Backend
from service.core.batching import SampleQueue
from service.core.errors import EvapError, UnknownSessionError
from service.core.record import SessionRecord

DEFAULT_WINDOW = 500  # ring-buffer length for backends without a context length
RATE_WINDOW_S = 10  # the sample rate is measured over the last 10 s


class Ring:
    """The last ``n`` samples and their estimates in a preallocated (n, nu + ny + 2 nx + 1)
    array, one row ``(u..., y..., x_hat..., x_std..., in_support)`` for the session's class;
    ``in_support`` is 1, 0 or NaN (the backend does not say). 32 KB per session at n = 500
    for the evaporator (8 columns)."""

    def __init__(self, n: int, nu: int, ny: int, nx: int):
        self.nu, self.ny, self.nx = nu, ny, nx
        self._a = np.zeros((n, self.columns(nu, ny, nx)))
        self._count = 0
        self._y = slice(nu, nu + ny)
        self._x = slice(nu + ny, nu + ny + nx)
        self._s = slice(nu + ny + nx, nu + ny + 2 * nx)

    @staticmethod
    def columns(nu: int, ny: int, nx: int) -> int:
        return nu + ny + 2 * nx + 1

    @classmethod
    def of(cls, n: int, pc) -> Ring:
        """A ring for a session of class ``pc`` (a :class:`plants.declaration.PlantClass`)."""
        return cls(n, pc.nu, pc.ny, pc.nx)

    def push(self, u: np.ndarray, y: np.ndarray, est: Estimate) -> None:
        row = self._a[self._count % len(self._a)]
        row[:self.nu], row[self._y], row[self._x], row[self._s] = u, y, est.x_hat, est.x_std
        row[-1] = np.nan if est.in_support is None else float(est.in_support)
        self._count += 1

    def __len__(self) -> int:
        return min(self._count, len(self._a))

    def array(self) -> np.ndarray:
        """(len, columns) copy, oldest first."""
        n, i = len(self._a), self._count % len(self._a)
        if self._count < n:
            return self._a[:self._count].copy()
        return np.concatenate((self._a[i:], self._a[:i]))  # (np.roll: the same, 2x slower)

    def split(self, a: np.ndarray) -> dict[str, np.ndarray]:
        """Rows of :meth:`array` (or :meth:`last`) by column group: u, y, x_hat, x_std,
        in_support."""
        return {"u": a[..., :self.nu], "y": a[..., self._y], "x_hat": a[..., self._x],
                "x_std": a[..., self._s], "in_support": a[..., -1]}

    def last(self) -> np.ndarray:
        """The newest row (a view); only when ``len(self) > 0``."""
        return self._a[(self._count - 1) % len(self._a)]

    def from_rows(self, rows: np.ndarray) -> Ring:
        """This (empty) ring holding ``rows`` (m, columns), oldest first (its latest n if
        m > n); ``ValueError`` if their columns are not this ring's."""
        if rows.ndim != 2 or rows.shape[1] != self._a.shape[1]:
            raise ValueError(f"a ring of shape {rows.shape}; this class's has "
                             f"{self._a.shape[1]} columns")
        rows = rows[-len(self._a):]
        self._a[:len(rows)] = rows
        self._count = len(rows)
        return self


class RateMeter:
    """Samples per second over the last ``window_s`` seconds, from the samples' arrival times.

    One counter per whole second in a ring (bounded state, O(1) per sample): the rate is the
    count of the last ``window_s`` seconds (the current one partly elapsed) over the time they
    cover, or over the time since the first sample when that is shorter (at least 1 s, so a
    first burst does not read as an absurd rate).
    """

    def __init__(self, window_s: int = RATE_WINDOW_S):
        self._counts = [0] * window_s
        self._second: int | None = None  # the whole second the newest counter holds
        self._first: float | None = None  # arrival time of the first sample

    def _advance(self, second: int) -> None:
        if self._second is None:
            self._second = second
            return
        w = len(self._counts)
        for s in range(self._second + 1, min(second, self._second + w) + 1):
            self._counts[s % w] = 0  # seconds without samples since the newest counter
        self._second = max(self._second, second)

    def add(self, t: float, n: int = 1) -> None:
        if self._first is None:
            self._first = t
        second = int(t)
        self._advance(second)
        if second > self._second - len(self._counts):  # not older than the window
            self._counts[second % len(self._counts)] += n

    def rate(self, now: float) -> float:
        if self._first is None:
            return 0.0
        self._advance(int(now))
        covered = len(self._counts) - 1 + (now - int(now))
        return sum(self._counts) / max(1.0, min(covered, now - self._first))


@dataclass(eq=False)
class Session:
    id: str
    backend: Backend  # of the session's plant class: backend.plant
    params: np.ndarray | None
    window: Ring
    created_at: float = field(default_factory=time.time)
    last_seen_at: float = field(default_factory=time.time)
    last_seen: float = field(default_factory=time.monotonic)
    filter: Any = None  # set once opened in the backend's worker thread
    k: int = -1
    last: Estimate | None = None
    n_outside_support: int = 0  # samples whose input lay outside the model's input support
    rate: RateMeter = field(default_factory=RateMeter)
    queue: SampleQueue = field(default_factory=SampleQueue)  # its jobs, pending, busy
    closed: str | None = None  # why it was closed, once closed
    open_task: asyncio.Task | None = None
    version: int = 0  # commits so far in this process: a snapshot is due when it changed
    restored: dict | None = None  # restored from a snapshot: at_k, snapshot_at, clean, ...
    notice_due: bool = False  # after a crash: say so on evap/<id>/error before the next one
    # The router's stamp (ntp64, router id) of the last Zenoh sample applied, when replicated:
    # a replica taking the session over applies only the samples stamped after it.
    stamp: tuple[int, str] | None = None
    handed_over: bool = False  # removed because another replica owns it now (record kept)
    released: bool = False  # its next snapshot hands it over (the record says so)

    @property
    def pending(self) -> int:
        return self.queue.pending

    def commit(self, est: Estimate, u: np.ndarray, y: np.ndarray) -> None:
        self.k, self.last = est.k, est
        self.window.push(u, y, est)
        self.version += 1
        if est.in_support is False:
            self.n_outside_support += 1

    def closed_error(self) -> EvapError:
        return UnknownSessionError(f"session {self.id!r} was {self.closed}")

    def record(self, now: float) -> SessionRecord:
        """Event loop, while no round holds the session: its state as plain data (copies of
        what changes; estimates are never changed once made)."""
        model = self.backend.model_of(self.filter)
        last = None if self.last is None else {
            "k": self.last.k, "x_hat": self.last.x_hat, "x_std": self.last.x_std,
            "in_support": self.last.in_support}
        return SessionRecord(
            session_id=self.id, backend=self.backend.name, plant=self.backend.plant.name,
            k=self.k, params=self.params,
            created_at=self.created_at, last_seen_at=self.last_seen_at,
            n_outside_support=self.n_outside_support, last=last, ring=self.window.array(),
            filter=self.backend.snapshot(self.filter), snapshot_at=now,
            model_digest=None if model is None else model["digest"],
            # the owner, as service.core.tenancy reads it off the id (its first chunk)
            tenant=self.id.partition(".")[0] if "." in self.id else None,
            extra={**({} if self.stamp is None else {"stamp": list(self.stamp)}),
                   **({"released": True} if self.released else {})})
