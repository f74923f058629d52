"""Who may touch a session (SPEC 7): access keys, tenants, the dashboard's cookie.

- :mod:`.keyfile`: the keys file (``tenant role sha256hex``), roles, constant-time match.
- :mod:`.principal`: who is asking (tenant, role, scope).
- :mod:`.authenticate`: ``authenticate(scope, access)``, the one function that every HTTP
  request runs (the routes' dependencies and the sample fast path), and ``authorize``.
- :mod:`.cookie`: the dashboard's signed, read-only login cookie.

Plain Python: imports :mod:`service.core.errors` and :mod:`service.core.tenancy` (session
ids ``<tenant>.<name>``) and nothing of the web layer, so the store and
the Zenoh side may use it. ``python -m service.keys`` is the command line.
"""

from service.access.authenticate import Access, authenticate, authorize, key_entry, require
from service.access.keyfile import KeyEntry, KeySet, KeysFileError, Role
from service.access.principal import ANONYMOUS, Principal

__all__ = ["ANONYMOUS", "Access", "KeyEntry", "KeySet", "KeysFileError", "Principal", "Role",
           "authenticate", "authorize", "key_entry", "require"]
