"""Which sessions exist, and who may see them: the lookups of the session store.

Tenancy (SPEC 7) is enforced here, once: a lookup with a ``scope`` (a tenant) finds only
that tenant's sessions, ids ``<tenant>.<name>`` (:mod:`service.core.tenancy`), and answers
any other id exactly as an unknown one; a tenant may name its sessions with or without its
prefix (``<name>`` alone is ``<tenant>.<name>``).
"""

from __future__ import annotations

from service.core.errors import UnknownSessionError
from service.core.metrics import Metrics
from service.core.session import Session
from service.core.tenancy import in_scope, namespaced


class Registry:
    """The sessions by id, in creation order, and the gauge of how many are open."""

    def __init__(self, metrics: Metrics):
        self.metrics = metrics
        self._sessions: dict[str, Session] = {}

    def __len__(self) -> int:
        return len(self._sessions)

    def values(self) -> list[Session]:
        return list(self._sessions.values())

    def ids(self, scope: str | None = None) -> list[str]:
        return [sid for sid in self._sessions if in_scope(sid, scope)]

    def count(self, scope: str | None = None) -> int:
        return len(self._sessions) if scope is None else len(self.ids(scope))

    def add(self, s: Session) -> None:
        """Register ``s`` (created here, or restored by :mod:`service.core.restore`)."""
        self._sessions[s.id] = s
        self.metrics.sessions.labels(backend=s.backend.name).inc()

    def forget(self, s: Session) -> None:
        """Unregister ``s`` and nothing else: its record stays in the state store."""
        if self._sessions.get(s.id) is s:
            del self._sessions[s.id]
            self.metrics.sessions.labels(backend=s.backend.name).dec()

    def get(self, sid: str, scope: str | None = None) -> Session:
        """The session ``sid`` of ``scope``; unknown, or another tenant's: the same 404 with
        the same body. A tenant may name its sessions with or without its prefix, as
        ``create`` takes them (``line-3`` is ``<tenant>.line-3``)."""
        s = self.find(sid, scope)
        if s is None:
            raise UnknownSessionError(f"no session {sid!r}")
        return s

    def find(self, sid: str, scope: str | None = None) -> Session | None:
        # namespaced() keeps an id already in the scope's namespace and prefixes any other,
        # so another tenant's id can only ever name a session of the caller's own
        return self._sessions.get(sid if scope is None else namespaced(scope, sid))

    def page(self, offset: int, limit: int, query: str = "",
             scope: str | None = None) -> tuple[int, list[Session]]:
        """Sessions of ``scope`` in creation order whose id, plant class or backend contains
        ``query`` (any case): their number and the ``limit`` of them from ``offset``."""
        q = query.lower()
        mine = self._sessions.values() if scope is None else \
            [s for s in self._sessions.values() if in_scope(s.id, scope)]
        matched = [s for s in mine if q in s.id.lower() or q in s.backend.name
                   or q in s.backend.plant.name] if q \
            else list(mine)
        return len(matched), matched[offset:offset + limit]
