"""Where a session lives: the one question the core asks about replicas.

The core (sessions, batching, backends, the Zenoh bridge's sample path, the REST routers)
asks a :class:`Placement` whether it should apply a session's samples itself
(:meth:`~Placement.is_local`) or, if not, which replica should (:meth:`~Placement.owner`).
It never learns how that answer is reached: :class:`LocalPlacement` (one process, every
session local) is the default, and ``service.cluster.membership.Membership`` answers the
same protocol from the live replicas behind a Zenoh router (SPEC 9).

This module imports nothing of the service, of Zenoh or of FastAPI, so that every layer
may import it and ``service.cluster`` stays a room the core never enters.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable


@runtime_checkable
class Placement(Protocol):
    """Who owns a session, as this replica sees it now.

    ``replica_id`` names this process (estimates carry it); ``epoch`` grows each time this
    replica's view of the live replicas changes (estimates carry it too: with the replica it
    tells which view an estimate was made under). An epoch is this replica's own counter,
    not agreed between replicas.
    """

    @property
    def replica_id(self) -> str: ...

    @property
    def epoch(self) -> int: ...

    def owner(self, session_id: str) -> str:
        """The replica id that owns ``session_id`` now."""
        ...

    def is_local(self, session_id: str) -> bool:
        """Whether this replica owns ``session_id`` now (applies its samples, publishes)."""
        ...


class LocalPlacement:
    """One process: every session is local, the view never changes (epoch 0)."""

    def __init__(self, replica_id: str = "local"):
        self._replica_id = replica_id

    @property
    def replica_id(self) -> str:
        return self._replica_id

    @property
    def epoch(self) -> int:
        return 0

    def owner(self, session_id: str) -> str:
        return self._replica_id

    def is_local(self, session_id: str) -> bool:
        return True
