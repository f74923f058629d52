"""Who is asking: a :class:`Principal` (tenant, role, what it sees, how it proved it)."""

from __future__ import annotations

from dataclasses import dataclass

from service.access.keyfile import Role


@dataclass(frozen=True)
class Principal:
    tenant: str | None  # None: anonymous (the service without keys)
    role: Role
    sees_all: bool  # an admin key (or anonymous): every tenant's sessions
    via: str  # "key", "cookie" (the dashboard's, reading only) or "anonymous"

    @property
    def scope(self) -> str | None:
        """The store's lookup scope: the tenant, or None for every session."""
        return None if self.sees_all else self.tenant


ANONYMOUS = Principal(None, Role.admin, True, "anonymous")
