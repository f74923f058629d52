"""Which replica owns a session: rendezvous (highest-random-weight) hashing.

Every replica scores every (session id, replica id) pair with the same stable hash and the
session belongs to the live replica with the highest score. Any two replicas that see the
same set of live replicas therefore agree on every owner without talking to each other; a
replica that leaves gives up only its own sessions (each to its runner-up), and one that
joins takes about 1/n of them, from every other replica alike.

The score is the first 8 bytes of BLAKE2b-512 over ``"<session id>/<replica id>"``, read as
a big-endian unsigned integer: the same in every process and on every machine, unlike
Python's salted ``hash()``. A replica id never holds a '/', so the text names the pair
unambiguously. BLAKE2b-512 is OpenSSL's ``blake2b512``, so HAProxy computes the same owner
(``deploy/evap_owner.lua``). Ties (probability 2^-64 per pair) go to the greater replica id,
so the owner is a function of the set alone.

Pure functions of strings: imports nothing of the service, of Zenoh or of asyncio.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable

# A replica id is one chunk of a Zenoh key (``evap/@replicas/<id>``): no '/', no wildcards.
REPLICA_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def check_replica_id(replica_id: str) -> str:
    """``replica_id`` if it is valid, else :class:`ValueError` saying what a valid one is."""
    if not isinstance(replica_id, str) or not REPLICA_ID.fullmatch(replica_id):
        raise ValueError(
            f"replica id {replica_id!r} is not valid: use 1 to 64 letters, digits, '_', '.' "
            "or '-', starting with a letter or digit (set EVAP_REPLICA_ID)")
    return replica_id


def score(session_id: str, replica_id: str) -> int:
    """The rendezvous weight of ``replica_id`` for ``session_id``: an unsigned 64-bit int."""
    digest = hashlib.blake2b(f"{session_id}/{replica_id}".encode()).digest()  # 64 bytes
    return int.from_bytes(digest[:8], "big")


def owner(session_id: str, replicas: Iterable[str]) -> str | None:
    """The replica of ``replicas`` that owns ``session_id`` (None if there are none)."""
    return max(replicas, key=lambda r: (score(session_id, r), r), default=None)


def ranking(session_id: str, replicas: Iterable[str]) -> list[str]:
    """``replicas`` from owner to last resort: who takes over when the ones before leave."""
    return sorted(replicas, key=lambda r: (score(session_id, r), r), reverse=True)
