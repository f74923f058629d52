"""The dashboard's login cookie: a key's id and an expiry, signed by the process.

The page exchanges a key for this cookie (``POST /dashboard/login``); the cookie is
``HttpOnly`` (page scripts never see it), ``SameSite=Strict`` and grants reading only. Its
value names the key by id, never holds it, and carries an HMAC-SHA256 under a random secret
of this process: it dies with a restart, after ``MAX_AGE_S``, or once its key is revoked
(the key id must still be in the file when the cookie is used).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time

COOKIE_NAME = "evap_dashboard"
MAX_AGE_S = 12 * 3600


class CookieSigner:
    def __init__(self, secret: bytes | None = None, max_age_s: int = MAX_AGE_S):
        self._secret = secret or secrets.token_bytes(32)
        self.max_age_s = max_age_s

    def _mac(self, message: str) -> str:
        return hmac.new(self._secret, message.encode(), hashlib.sha256).hexdigest()

    def sign(self, key_id: str, now: float | None = None) -> str:
        expires = int((time.time() if now is None else now) + self.max_age_s)
        message = f"{key_id}.{expires}"
        return f"{message}.{self._mac(message)}"

    def verify(self, token: str, now: float | None = None) -> str | None:
        """The key id of a valid, unexpired token, else None."""
        if len(token) > 128:
            return None
        key_id, _, rest = token.partition(".")
        expires, _, mac = rest.partition(".")
        if not (key_id and expires.isdigit() and mac):
            return None
        if not hmac.compare_digest(mac.encode(), self._mac(f"{key_id}.{expires}").encode()):
            return None
        if int(expires) < (time.time() if now is None else now):
            return None
        return key_id
