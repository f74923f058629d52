"""A replica's say over the samples its Zenoh bridge receives, and the ring of those it
keeps instead of applying (SPEC 9).

Every replica receives every plant's samples. The bridge asks :class:`SampleRouting` (its
``routing``) before decoding anything: a sample of a session another replica owns is kept
in the bounded ring of foreign samples with the router's stamp (``EVAP_FOREIGN_RING`` of
them, the newest; ``evap_zenoh_foreign_total``), and so is one of a session this replica is
taking over (``held``, or not yet admitted). A replica that takes a session over replays
from the ring the samples stamped after the snapshot it loaded (:meth:`replay`).

The Zenoh thread calls :meth:`keep` and reads ``placement`` (a view is replaced whole: safe
from that thread); everything else runs on the event loop.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from service.core.metrics import Metrics
    from service.core.placement import Placement

Stamp = tuple[int, str]  # the router's hybrid-logical-clock time (ntp64) and its id


class SampleRouting:
    def __init__(self, placement: Placement, admit: Callable[[str], bool], size: int,
                 metrics: Metrics):
        self.placement = placement  # who owns a session: the replica, once it has a view
        self.held: set[str] = set()  # local sessions whose samples go to the ring (handoff)
        self._admit = admit  # a local session not open here: may its sample create it?
        self._ring: collections.deque[tuple[str, Stamp | None, bytes]] = \
            collections.deque(maxlen=size)
        self._lock = threading.Lock()
        self._foreign = metrics.zenoh_foreign

    def holds_back(self, sid: str, open_here: bool) -> bool:
        """Event loop: the sample of local session ``sid`` waits in the ring (being taken
        over, or not open here and not admitted: held for a take-over)."""
        return sid in self.held or (not open_here and not self._admit(sid))

    def keep(self, sid: str, stamp: Stamp | None, payload: bytes, foreign: bool = True) -> None:
        """Any thread: keep a sample this replica does not apply now (the newest
        ``EVAP_FOREIGN_RING`` are kept); counted if another replica owns its session."""
        with self._lock:
            self._ring.append((sid, stamp, payload))
        if foreign:
            self._foreign.inc()

    def replay(self, sid: str, after: Stamp | None,
               apply: Callable[[str, bytes, Stamp], None]) -> int:
        """Event loop, once ``sid`` is this replica's (restored or new): ``apply``, in the
        router's order, the kept samples of ``sid`` stamped after ``after`` (None: all);
        returns how many. Samples without a stamp cannot be placed and are not replayed."""
        with self._lock:
            mine = [(st, p) for s, st, p in self._ring if s == sid and st is not None]
        mine.sort(key=lambda e: e[0])
        n = 0
        for st, payload in mine:
            if after is None or st > after:
                apply(sid, payload, st)
                n += 1
        return n

    def count_kept(self, after: dict[str, Stamp | None]) -> int:
        """How many kept samples of these sessions are stamped after ``after[sid]`` (what a
        release leaves to the new owner's ring: its log says so, to compare with the take's)."""
        with self._lock:
            return sum(1 for sid, st, _ in self._ring
                       if sid in after and st is not None and (after[sid] is None
                                                               or st > after[sid]))

    def oldest(self) -> Stamp | None:
        """The stamp of the oldest sample the ring still holds (what it covers from)."""
        with self._lock:
            return next((st for _, st, _ in self._ring if st is not None), None)
