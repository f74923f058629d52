"""Authenticated Zenoh (SPEC 7): the users file and the access control of the service's router.

With ``EVAP_ZENOH_MODE=router`` and ``EVAP_ZENOH_USERS``, the service is the Zenoh router the
plants connect to in client mode, with a user name and password (Zenoh's
``transport/auth/usrpwd``; the users file is its ``dictionary_file``, ``user:password``
lines): a participant without valid credentials cannot open a session. The service then
installs Zenoh access control (``access_control``, default *deny*) built from the users:

- user ``T`` (a tenant) reaches the sessions ``T.<name>`` (key chunk ``T.$*``), user ``T.P``
  the session ``T.P`` only: the same ids as the REST tenants' (:mod:`service.core.tenancy`);
- it may put on ``evap/<its sessions>/samples`` and declare subscribers on
  ``evap/<its sessions>/x_hat`` and ``.../error``; the router forwards it only the ``x_hat``
  and ``error`` of its sessions, and the declaration of the service's ``evap/*/samples``
  subscriber (so that its publishers match); everything else is denied;
- nobody but the service (the router's own session, which the rules do not filter) puts on
  ``x_hat`` or ``error``: a plant's forged estimate never leaves the plant.

Passwords stay in the users file, which Zenoh reads itself; this module reads the names
only (and checks the lines, so a malformed file stops the start naming file and line).
Imports :mod:`service.core.tenancy` and nothing else of the service.
"""

from __future__ import annotations

import re
from pathlib import Path

from service.core.tenancy import TENANT_PATTERN

USER_RE = re.compile(rf"({TENANT_PATTERN})(\.[A-Za-z0-9_-]{{1,32}})?")


class UsersFileError(ValueError):
    """The Zenoh users file cannot be read or a line is not ``user:password``."""


def read_users(path: Path) -> list[str]:
    """The user names of a usrpwd dictionary file, each line checked."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise UsersFileError(f"{path}: cannot read the Zenoh users file: {exc}") from None
    users: dict[str, int] = {}
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()  # the final newline
    if not lines:
        raise UsersFileError(f"{path}: no users (one 'user:password' line per user)")
    for n, line in enumerate(lines, 1):
        where = f"{path}:{n}"
        user, sep, password = line.rstrip("\r").partition(":")
        if not sep:
            raise UsersFileError(f"{where}: expected 'user:password' (Zenoh's usrpwd format: no "
                                 "comments, no blank lines)")
        if not USER_RE.fullmatch(user):
            raise UsersFileError(f"{where}: user {user!r} must be a tenant (1 to 31 letters, "
                                 "digits, '_' or '-') or '<tenant>.<plant>'")
        if not password:
            raise UsersFileError(f"{where}: user {user!r} has an empty password")
        if user in users:
            raise UsersFileError(f"{where}: user {user!r} again (first on line {users[user]})")
        users[user] = n
    return list(users)


def sessions_chunk(user: str) -> str:
    """The key chunk of a user's sessions: ``T.$*`` for tenant ``T``, ``T.P`` for ``T.P``."""
    return user if "." in user else f"{user}.$*"


def acl_config(users: list[str]) -> dict:
    """The ``access_control`` section for ``users`` (see the module docstring)."""
    rules, subjects, policies = [], [], []
    for i, user in enumerate(users):
        mine = sessions_chunk(user)
        out = [f"evap/{mine}/x_hat", f"evap/{mine}/error"]
        ids = [f"u{i}-put-samples", f"u{i}-subscribe", f"u{i}-receive", f"u{i}-match"]
        rules += [
            {"id": ids[0], "permission": "allow", "flows": ["ingress"], "messages": ["put"],
             "key_exprs": [f"evap/{mine}/samples"]},
            {"id": ids[1], "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_subscriber"], "key_exprs": out},
            {"id": ids[2], "permission": "allow", "flows": ["egress"], "messages": ["put"],
             "key_exprs": out},
            # the service's subscriber, so that the plant's publishers see a match
            {"id": ids[3], "permission": "allow", "flows": ["egress"],
             "messages": ["declare_subscriber"], "key_exprs": ["evap/*/samples"]},
        ]
        subjects.append({"id": f"u{i}", "usernames": [user]})
        policies.append({"id": f"u{i}-policy", "rules": ids, "subjects": [f"u{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}
