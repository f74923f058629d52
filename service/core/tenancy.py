"""Whose session is it: the naming rule of tenants' sessions (plain functions, no imports).

A session created by a tenant's key has the id ``<tenant>.<name>``: the tenant is the id's
first dot-separated chunk, and tenant names hold no dot. So the owner of a session is read
off its id everywhere the same way (the store's lookups, the Zenoh access control's key
expressions ``evap/<tenant>.$*/samples``), and two tenants' ids can never collide (a
tenant's ``session_exists`` says nothing about another tenant's sessions).

A lookup *scope* is a tenant name (that tenant's sessions only) or None (every session: an
admin key, or the service without keys).
"""

from __future__ import annotations

import re

TENANT_PATTERN = r"[A-Za-z0-9_-]{1,31}"
TENANT_RE = re.compile(TENANT_PATTERN)
MAX_SESSION_ID = 64  # schemas.SessionId: ids are Zenoh key chunks of at most 64 characters


def in_scope(session_id: str, scope: str | None) -> bool:
    """Whether a caller limited to ``scope`` may see ``session_id``."""
    return scope is None or (session_id.startswith(scope) and session_id[len(scope):][:1] == ".")


def namespaced(tenant: str | None, name: str) -> str:
    """The id of a session ``name`` that ``tenant`` creates: ``<tenant>.<name>`` unless it is
    that already (None: no tenant, the name as given)."""
    if tenant is None or in_scope(name, tenant):
        return name
    return f"{tenant}.{name}"
