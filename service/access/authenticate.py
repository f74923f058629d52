"""``authenticate(scope, access)``: the one function every request runs (the routes through
their dependency, the sample fast path directly), and :func:`authorize` on top of it.

It reads the ASGI scope only (headers, client address, method): no framework object, so the
ASGI fast path and the FastAPI dependencies run the same code. The rules (SPEC 7):

- With a keys file: ``Authorization: Bearer <key>`` names a key of the file (else 401); or,
  for GET and HEAD only, the dashboard's cookie (a reading principal; it never authorises a
  POST or a DELETE, so a page on another site cannot make a browser change anything).
- Without one: loopback clients are anonymous (they see every session, as before keys
  existed); any other address gets 401 saying to configure keys, unless
  ``EVAP_ALLOW_ANONYMOUS=1``.

Every refusal is an :class:`~service.core.errors.UnauthorizedError` (401, ``WWW-Authenticate:
Bearer``) or :class:`~service.core.errors.ForbiddenError` (403): an empty, malformed, huge or
repeated header is a 401 like an unknown key, never a 500, and no detail echoes the key.
"""

from __future__ import annotations

import functools
import ipaddress
import logging
import re
from pathlib import Path

from service.access.cookie import COOKIE_NAME, CookieSigner
from service.access.keyfile import MAX_KEY_LEN, KeyEntry, KeySet, KeysFileError, Role
from service.access.principal import ANONYMOUS, Principal
from service.core.errors import ForbiddenError, UnauthorizedError

log = logging.getLogger("evap.access")

# RFC 6750 b64token after "Bearer" and one or more spaces
_BEARER = re.compile(rb"[Bb][Ee][Aa][Rr][Ee][Rr] +([A-Za-z0-9\-._~+/]+=*) *")
_READ_METHODS = ("GET", "HEAD")
NO_KEYS = ("this service has no access keys configured, so it serves only clients on its own "
           "machine (loopback): set EVAP_API_KEYS to a keys file (python -m service.keys add "
           "TENANT --role reader|writer|admin --file PATH) and send 'Authorization: Bearer "
           "<key>', or set EVAP_ALLOW_ANONYMOUS=1 to serve every address without keys")
NEED_KEY = ("this request needs an access key: send 'Authorization: Bearer <key>' (an operator "
            "makes one with python -m service.keys add TENANT --role ROLE)")


class Access:
    """The service's access state: the keys (None: no keys file), the flags, the cookie
    signer. Built in the app's lifespan; :meth:`reload` re-reads the file (SIGHUP)."""

    def __init__(self, keys_path: Path | None = None, allow_anonymous: bool = False,
                 metrics_public: bool = False):
        self.path = Path(keys_path) if keys_path is not None else None
        self.keys: KeySet | None = None
        self._principals: dict[KeyEntry, Principal] = {}
        if self.path is not None:
            self._use(KeySet.load(self.path))
        self.allow_anonymous = allow_anonymous
        self.metrics_public = metrics_public
        self.cookies = CookieSigner()
        if self.keys is not None and allow_anonymous:
            log.warning("EVAP_ALLOW_ANONYMOUS is ignored: a keys file is configured")

    @classmethod
    def from_settings(cls, settings) -> Access:
        return cls(settings.api_keys, settings.allow_anonymous, settings.metrics_public)

    def reload(self) -> bool:
        """Re-read the keys file; a malformed one is logged and the keys stay as they were."""
        if self.path is None:
            return False
        try:
            keys = KeySet.load(self.path)
        except KeysFileError as exc:
            log.error("keys file not reloaded, the previous keys stay: %s", exc)
            return False
        self._use(keys)
        log.warning("keys file %s reloaded: %d keys", self.path, len(keys))
        return True

    def _use(self, keys: KeySet) -> None:
        # one Principal per key, made once: a request looks its principal up by the digest
        # (a bytes object caches its hash; a frozen dataclass hashes all its fields each time)
        self._principals = {e.digest: Principal(e.tenant, e.role, e.role is Role.admin, "key")
                            for e in keys.entries}
        self.keys = keys

    def principal(self, entry: KeyEntry) -> Principal:
        return self._principals.get(entry.digest) or Principal(entry.tenant, entry.role,
                                                        entry.role is Role.admin, "key")

    def cookie_for(self, entry: KeyEntry) -> str:
        return self.cookies.sign(entry.key_id)


def _is_loopback(client) -> bool:
    if not client:
        return False  # no peer address (a unix socket, a test transport): not loopback
    return _loopback_host(client[0])


@functools.lru_cache(maxsize=4096)  # parsing an address costs more than the rest of a check
def _loopback_host(host: str) -> bool:
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False
    mapped = getattr(ip, "ipv4_mapped", None)
    return (mapped or ip).is_loopback


def _cookie(raw: bytes) -> str | None:
    """The value of the dashboard's cookie in a Cookie header, if any."""
    for part in raw.split(b";"):
        name, eq, value = part.strip().partition(b"=")
        if eq and name == COOKIE_NAME.encode():
            return value.decode("latin-1")
    return None


def key_entry(scope, access: Access) -> KeyEntry:
    """The key entry of the request's bearer key; 401 if there is none or it is not valid."""
    auth = None
    for name, value in scope["headers"]:
        if name == b"authorization":
            if auth is not None:
                raise UnauthorizedError("more than one Authorization header")
            auth = value
    if auth is None:
        raise UnauthorizedError(NEED_KEY)
    if len(auth) > MAX_KEY_LEN + 16:
        raise UnauthorizedError(f"the Authorization header is too long for a key (at most "
                                f"{MAX_KEY_LEN} characters)")
    m = _BEARER.fullmatch(auth)
    if m is None:
        raise UnauthorizedError("the Authorization header must be 'Bearer <key>' (one key, "
                                "letters, digits and -._~+/ only)")
    entry = access.keys.match(m.group(1).decode("ascii")) if access.keys is not None else None
    if entry is None:
        raise UnauthorizedError("unknown or revoked key",
                                {"WWW-Authenticate": 'Bearer realm="evap", error="invalid_token"'})
    return entry


def authenticate(scope, access: Access) -> Principal:
    """The principal of an ASGI HTTP request (see the module docstring); raises 401."""
    if access.keys is None:
        if access.allow_anonymous or _is_loopback(scope.get("client")):
            return ANONYMOUS
        raise UnauthorizedError(NO_KEYS)
    headers = scope["headers"]
    if scope.get("method") in _READ_METHODS and not any(name == b"authorization"
                                                        for name, _ in headers):
        for name, value in headers:
            if name == b"cookie" and (token := _cookie(value)) is not None:
                key_id = access.cookies.verify(token)
                entry = access.keys.by_id(key_id) if key_id is not None else None
                if entry is None:
                    raise UnauthorizedError("the dashboard's login has expired or its key was "
                                            "revoked: log in again with a key")
                return Principal(entry.tenant, Role.reader, entry.role is Role.admin, "cookie")
    return access.principal(key_entry(scope, access))


def require(p: Principal, role: Role) -> Principal:
    """``p`` if its role is at least ``role``, else 403 saying what is needed."""
    if p.role < role:
        if p.via == "cookie":
            raise ForbiddenError("the dashboard's login only reads: send the key itself "
                                 "('Authorization: Bearer <key>') to change anything")
        raise ForbiddenError(f"this key's role is {p.role.name}; this request needs "
                             f"{role.name} or above")
    return p


def authorize(scope, access: Access, role: Role) -> Principal:
    return require(authenticate(scope, access), role)
