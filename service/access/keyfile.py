"""The access keys file: ``tenant role sha256hex`` lines, ``#`` comments.

A key is a random URL-safe string (256 bits, ``evap_`` prefixed so that secret scanners know
it); the file holds its SHA-256 digest only, never the key. :class:`KeySet` is the parsed
file: :meth:`KeySet.match` finds a key's entry comparing digests in constant time (every
entry is compared, with :func:`hmac.compare_digest`). A malformed file is a
:class:`KeysFileError` naming the file and line. :func:`add_key`, :func:`revoke` and
:func:`entries` are what ``python -m service.keys`` does.

Imports nothing of the service but :mod:`service.core.tenancy`.
"""

from __future__ import annotations

import datetime
import enum
import hashlib
import hmac
import os
import re
import secrets
import tempfile
from dataclasses import dataclass
from pathlib import Path

from service.core.tenancy import TENANT_RE

KEY_PREFIX = "evap_"
KEY_BYTES = 32  # 256 bits of randomness
MAX_KEY_LEN = 256  # longer Authorization values are refused before hashing
_HEX = re.compile(r"[0-9a-f]{64}")


class Role(enum.IntEnum):
    """What a key may do: ``reader`` < ``writer`` < ``admin``."""

    reader = 1  # list, read, events, dashboard, metrics of its tenant's sessions
    writer = 2  # also create, post samples to, delete them
    admin = 3  # all of it, for every tenant


class KeysFileError(ValueError):
    """The keys file cannot be read or a line is not ``tenant role sha256hex``."""


def digest(key: str) -> bytes:
    return hashlib.sha256(key.encode()).digest()


def new_key() -> str:
    return KEY_PREFIX + secrets.token_urlsafe(KEY_BYTES)


@dataclass(frozen=True)
class KeyEntry:
    tenant: str
    role: Role
    digest: bytes
    line: int
    note: str = ""  # the line's comment, if any

    @property
    def key_id(self) -> str:
        """The digest's first 16 hex digits: how ``list`` and ``revoke`` name a key."""
        return self.digest.hex()[:16]


def _entry(path: Path, n: int, text: str) -> KeyEntry | None:
    body, _, comment = text.partition("#")
    fields = body.split()
    if not fields:
        return None
    where = f"{path}:{n}"
    if len(fields) != 3:
        raise KeysFileError(f"{where}: expected 'tenant role sha256hex', got {len(fields)} "
                            "fields")
    tenant, role, hexdigest = fields
    if not TENANT_RE.fullmatch(tenant):
        raise KeysFileError(f"{where}: tenant {tenant!r} must be 1 to 31 letters, digits, '_' "
                            "or '-' (no '.': session ids are '<tenant>.<name>')")
    if role not in Role.__members__:
        raise KeysFileError(f"{where}: role {role!r} is not one of reader, writer, admin")
    if not _HEX.fullmatch(hexdigest.lower()):
        raise KeysFileError(f"{where}: the third field must be the key's SHA-256 digest, 64 "
                            "hex digits (the key itself is never stored)")
    return KeyEntry(tenant, Role[role], bytes.fromhex(hexdigest), n, comment.strip())


class KeySet:
    """The keys of one reading of the file."""

    def __init__(self, entries: list[KeyEntry], path: Path | None = None):
        self.entries = entries
        self.path = path
        self._by_digest = {e.digest: e for e in entries}
        self._by_id = {e.key_id.encode(): e for e in entries}

    @classmethod
    def load(cls, path: Path) -> KeySet:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise KeysFileError(f"{path}: cannot read the keys file: {exc}") from None
        entries, seen = [], {}
        for n, line in enumerate(text.splitlines(), 1):
            e = _entry(path, n, line)
            if e is None:
                continue
            if e.digest in seen:
                raise KeysFileError(f"{path}:{n}: the same key as line {seen[e.digest]}")
            seen[e.digest] = n
            entries.append(e)
        return cls(entries, path)

    def __len__(self) -> int:
        return len(self.entries)

    def match(self, key: str) -> KeyEntry | None:
        """The entry of ``key``, or None.

        Found by its SHA-256 digest in a dict, then the digests compared in constant time.
        The lookup's timing depends on the digest only, never on the key's characters: what
        it could tell is how a SHA-256 image of the guess hashes, which says nothing of any
        key. A scan comparing every digest cost 29 us a request with 100 keys (measured by
        ``benchmarks.load --keys both``: ``auth_check_us``), growing with the file.
        """
        d = digest(key)
        e = self._by_digest.get(d)
        return e if e is not None and hmac.compare_digest(d, e.digest) else None

    def by_id(self, key_id: str) -> KeyEntry | None:
        """The entry whose :attr:`KeyEntry.key_id` is ``key_id`` (found as in :meth:`match`:
        the cookie's id is no secret, its signature is checked before)."""
        raw = key_id.encode()
        e = self._by_id.get(raw)
        return e if e is not None and hmac.compare_digest(raw, e.key_id.encode()) else None


# --- the file operations of ``python -m service.keys`` ------------------------------------
def add_key(path: Path, tenant: str, role: Role, note: str = "") -> str:
    """Append a new key's line to ``path`` (created 0600 if missing); returns the key."""
    if not TENANT_RE.fullmatch(tenant):
        raise KeysFileError(f"tenant {tenant!r} must be 1 to 31 letters, digits, '_' or '-'")
    path = Path(path)
    if path.exists():
        KeySet.load(path)  # refuse to append to a malformed file
    else:  # a new secrets folder is the owner's alone, like the file
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    key = new_key()
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    comment = f"# added {stamp}" + (f" {note}" if note else "")
    line = f"{tenant} {role.name} {digest(key).hex()}  {comment}\n"
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
    with os.fdopen(fd, "a", encoding="utf-8") as f:
        if f.tell() > 0 and not path.read_bytes().endswith(b"\n"):
            f.write("\n")
        f.write(line)
    return key


def revoke(path: Path, key_id: str | None = None, tenant: str | None = None) -> list[KeyEntry]:
    """Remove the lines of the key whose id starts with ``key_id`` (at least 8 hex digits,
    one key) or of every key of ``tenant``; the rest of the file (comments too) is kept.
    Returns the removed entries. The running service forgets them on SIGHUP."""
    path = Path(path)
    keys = KeySet.load(path)
    if key_id is not None:
        key_id = key_id.lower()
        if not re.fullmatch(r"[0-9a-f]{8,64}", key_id):
            raise KeysFileError(f"key id {key_id!r}: give at least 8 hex digits of the id that "
                                "'list' prints")
        gone = [e for e in keys.entries if e.digest.hex().startswith(key_id)]
        if len(gone) > 1:
            raise KeysFileError(f"key id {key_id!r} matches {len(gone)} keys: give more digits")
    else:
        gone = [e for e in keys.entries if e.tenant == tenant]
    if not gone:
        return []
    drop = {e.line for e in gone}
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    kept = "".join(line for n, line in enumerate(lines, 1) if n not in drop)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".keys-")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(kept)
    os.chmod(tmp, path.stat().st_mode & 0o777)
    os.replace(tmp, path)  # atomic: a reload never reads half a file
    return gone
