"""The shared state store: a Redis server that replicas snapshot their sessions to (SPEC 9).

``EVAP_STATE=redis://HOST:PORT/DB``. Layout (schema ``SCHEMA_VERSION``, every key under
``evap:``):

- ``evap:meta``: a hash, ``schema``, ``clean`` (``1`` after a graceful stop), ``closed_at``;
- ``evap:sessions``: the set of stored session ids;
- ``evap:sess:<sid>``: a hash, one per session: ``tenant``, ``backend``, ``k``,
  ``snapshot_at``, ``model_digest`` (absent when None), ``header`` and ``data``: the record
  as :func:`service.core.record.encode` writes it (JSON, and the arrays' raw bytes as they
  are: Redis values are binary; never a pickle);
- ``evap:gen:<sid>``: the session's generation, its fencing token. Absent reads as 0;
- ``evap:replica:<id>``: a live replica's claim of its id (a random token, with an expiry the
  replica refreshes: :mod:`service.cluster.claim`).

**Fencing.** A replica that takes a session over calls :meth:`RedisStore.claim` (or
:meth:`take`: claim, then load): the stored generation goes up by one and this store holds
the new value. Every :meth:`write` sends, per session, the generation this store holds (0 for
a session it never claimed: one it created); a Lua script compares it with the stored one and
refuses the write of *that* session (or its deletion) if the stored one is newer: the old
owner, still snapshotting, cannot overwrite its successor's state. The rest of the call lands.
Refused sessions are counted (``fenced_total``), listed (``last_fenced``), logged, and given to
``on_fenced`` (the replica's handoff hook: it no longer owns them). A deleted session keeps its
generation for ``TOMBSTONE_S`` so that a stale owner cannot bring it back.

**Atomic writes.** One call of :meth:`write` is one Lua script run: Redis applies it whole or
not at all (other clients see it all or none of it). A Redis that cannot be reached raises
(``redis.exceptions.ConnectionError``/``TimeoutError``): the snapshotter logs it, counts
``evap_snapshot_failures_total`` and retries.

**Opening.** :meth:`open` refuses with :class:`StateFileError` an unreachable Redis, a store
of another schema, and keys under ``evap:`` that are not such a store or a record that cannot
be read back, each naming the URL and what to do. With ``reset`` (``EVAP_STATE_RESET=1``),
such a store is moved aside rather than refused, as the SQLite store renames its file: every
key ``evap:X`` is renamed ``evap-aside-<stamp>:X`` (kept, not deleted; drop them with
``redis-cli --scan --pattern 'evap-aside-*' | xargs redis-cli del``) and the store starts
empty. ``open()`` reads and claims every record (one process, or the first replica);
``open(load=False)`` only checks the store (a replica: its sessions come by :meth:`take`).
The ``clean`` flag is the store's, not a replica's: it means what it means for one process.

Imports the ``redis`` client and the record encoding; never a web or Zenoh layer.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from urllib.parse import urlsplit

import redis
from redis.exceptions import RedisError, ResponseError

from service.core.record import SCHEMA_VERSION, RecordError, SessionRecord, decode, encode
from service.state.store import Opened, StateFileError, paced

log = logging.getLogger("evap.state")

PREFIX = "evap:"
META, INDEX = PREFIX + "meta", PREFIX + "sessions"
TOMBSTONE_S = 7 * 24 * 3600  # a deleted session's generation is kept this long
_RESET = ("set EVAP_STATE_RESET=1 to move its keys aside (renamed evap-aside-<stamp>:..., not "
          "deleted) and start without its sessions")


def _sess(sid: str) -> str:
    return f"{PREFIX}sess:{sid}"


def _gen(sid: str) -> str:
    return f"{PREFIX}gen:{sid}"


# KEYS: meta, index, then (sess, gen) per deletion, then (sess, gen) per record.
# ARGV: schema, clean, closed_at, n_deleted, tombstone_s, then per deletion: sid, generation;
#       per record: sid, generation, tenant, backend, k, snapshot_at, model_digest, header, data
#       (tenant and model_digest "" for None, with a flag field "t"/"m" saying which are set).
# Returns {refused sid, ...}, then 1 if the store had lost its meta (an empty Redis).
_WRITE = """
local n_del = tonumber(ARGV[4])
local tomb = tonumber(ARGV[5])
local lost = 0
if redis.call('HEXISTS', KEYS[1], 'schema') == 0 then
  lost = 1
  redis.call('HSET', KEYS[1], 'schema', ARGV[1])
end
local refused = {}
local function current(genkey, g)
  local stored = tonumber(redis.call('GET', genkey) or '0')
  return stored <= g
end
local a, k = 6, 3
for i = 1, n_del do
  local sid, g = ARGV[a], tonumber(ARGV[a + 1])
  if current(KEYS[k + 1], g) then
    redis.call('DEL', KEYS[k])
    redis.call('SREM', KEYS[2], sid)
    if redis.call('EXISTS', KEYS[k + 1]) == 1 then
      redis.call('EXPIRE', KEYS[k + 1], tomb)
    else
      redis.call('SET', KEYS[k + 1], g, 'EX', tomb)
    end
  else
    refused[#refused + 1] = sid
  end
  a, k = a + 2, k + 2
end
while a <= #ARGV do
  local sid, g = ARGV[a], tonumber(ARGV[a + 1])
  if current(KEYS[k + 1], g) then
    redis.call('DEL', KEYS[k])
    redis.call('HSET', KEYS[k], 'backend', ARGV[a + 3], 'k', ARGV[a + 4],
               'snapshot_at', ARGV[a + 5], 'header', ARGV[a + 7], 'data', ARGV[a + 8])
    if ARGV[a + 2] ~= '' then redis.call('HSET', KEYS[k], 'tenant', ARGV[a + 2]) end
    if ARGV[a + 6] ~= '' then redis.call('HSET', KEYS[k], 'model_digest', ARGV[a + 6]) end
    redis.call('SADD', KEYS[2], sid)
    redis.call('PERSIST', KEYS[k + 1])
  else
    refused[#refused + 1] = sid
  end
  a, k = a + 9, k + 2
end
redis.call('HSET', KEYS[1], 'clean', ARGV[2])
if ARGV[2] == '1' then redis.call('HSET', KEYS[1], 'closed_at', ARGV[3]) end
refused[#refused + 1] = lost
return refused
"""

# KEYS: the sessions' gen keys. Each goes up by one and loses a tombstone's expiry.
_CLAIM = """
local out = {}
for i, key in ipairs(KEYS) do
  out[i] = redis.call('INCR', key)
  redis.call('PERSIST', key)
end
return out
"""

# A replica id's claim: KEYS[1] the claim's key; ARGV[1] the holder's token, ARGV[2] the expiry
# in ms. Refresh: extend it if the token is ours (1), take it if it is free (1), else 0.
_REFRESH_CLAIM = """
local held = redis.call('GET', KEYS[1])
if held == ARGV[1] then
  redis.call('PEXPIRE', KEYS[1], ARGV[2])
  return 1
end
if not held then
  redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
  return 1
end
return 0
"""
# Release: delete it only if the token is still ours (compared in the script, atomically).
_RELEASE_CLAIM = """
if redis.call('GET', KEYS[1]) == ARGV[1] then
  return redis.call('DEL', KEYS[1])
end
return 0
"""

_FIELDS = ("tenant", "backend", "k", "snapshot_at", "model_digest", "header", "data")


def replica_key(replica_id: str) -> str:
    """The key of a replica id's claim (:meth:`RedisStore.claim_replica`)."""
    return f"{PREFIX}replica:{replica_id}"


class RedisStore:
    def __init__(self, url: str, reset: bool = False,
                 on_fenced: Callable[[list[str]], None] | None = None,
                 timeout_s: float = 5.0):
        parts = urlsplit(url)
        if parts.scheme != "redis" or not parts.hostname:
            raise StateFileError(f"EVAP_STATE={url!r}: expected redis://HOST:PORT/DB")
        self.url = url
        self.reset = reset
        self.on_fenced = on_fenced
        # Never the password in messages (a URL may carry one: redis://:secret@host/0).
        netloc = parts.hostname + (f":{parts.port}" if parts.port else "")
        self.description = f"redis://{netloc}{parts.path or '/0'}"
        self._client = redis.Redis.from_url(url, socket_connect_timeout=timeout_s,
                                            socket_timeout=timeout_s)
        self._write_script = self._client.register_script(_WRITE)
        self._claim_script = self._client.register_script(_CLAIM)
        self._refresh_claim = self._client.register_script(_REFRESH_CLAIM)
        self._release_claim = self._client.register_script(_RELEASE_CLAIM)
        self._gens: dict[str, int] = {}  # sid -> the generation this store holds
        self._lock = threading.Lock()
        self.fenced_total = 0
        self.last_fenced: list[str] = []

    # --- opening -----------------------------------------------------------------------
    def open(self, load: bool = True) -> Opened:
        try:
            self._client.ping()
        except RedisError as exc:
            raise StateFileError(
                f"cannot reach the state store at {self.description} ({exc}). The service did "
                "not start: start redis-server there (Debian: redis-server --port PORT), fix "
                "EVAP_STATE, or run with EVAP_STATE=off (sessions then do not survive a "
                "restart)") from None
        try:
            return self._open(load)
        except _UnreadableError as exc:
            if not self.reset:
                raise StateFileError(f"state store {self.description}: {exc}. The service did "
                                     f"not start, and the store is untouched: {_RESET}, or "
                                     "point EVAP_STATE elsewhere") from None
            stamp, n = self._move_aside()
            log.warning("state store %s: %s; EVAP_STATE_RESET=1: %d keys moved to "
                        "evap-aside-%s:*, starting without its sessions",
                        self.description, exc, n, stamp)
            opened = self._open(load)
            opened.notes.append(f"EVAP_STATE_RESET=1: {n} keys moved aside to "
                                f"evap-aside-{stamp}:*")
            return opened

    def _open(self, load: bool) -> Opened:
        c = self._client
        meta = {k.decode(): v.decode() for k, v in c.hgetall(META).items()}
        if "schema" not in meta:
            stray = next(iter(c.scan_iter(match=PREFIX + "*", count=100)), None)
            if stray is not None:
                raise _UnreadableError(f"keys under {PREFIX} ({stray.decode()!r}, ...) but no "
                                       f"{META} schema: not a state store of this service")
            c.hsetnx(META, "schema", str(SCHEMA_VERSION))
            meta["schema"] = str(SCHEMA_VERSION)
        try:
            schema = int(meta["schema"])
        except ValueError:
            raise _UnreadableError(f"schema {meta['schema']!r} is not a number") from None
        if schema != SCHEMA_VERSION:
            raise _UnreadableError(f"written with state schema {schema}; this service reads "
                                   f"{SCHEMA_VERSION}: run the service that wrote it, or")
        records = []
        if load:
            ids = sorted(s.decode() for s in c.smembers(INDEX))
            try:
                records = self._read(ids)
            except RecordError as exc:
                raise _UnreadableError(f"a session record cannot be read back ({exc})") from None
            self.claim([r.session_id for r in records])
        clean = meta.get("clean") == "1"
        closed_at = float(meta["closed_at"]) if "closed_at" in meta else None
        c.hset(META, "clean", "0")  # in use from now on: a crash leaves it marked unclean
        return Opened(records, clean, closed_at)

    def _move_aside(self) -> tuple[str, int]:
        stamp = time.strftime("%Y%m%dT%H%M%S")
        n = 0
        for key in list(self._client.scan_iter(match=PREFIX + "*", count=1000)):
            rest = key[len(PREFIX):]
            self._client.rename(key, f"evap-aside-{stamp}:".encode() + rest)
            n += 1
        return stamp, n

    # --- handoff -----------------------------------------------------------------------
    def claim(self, session_ids: Iterable[str]) -> dict[str, int]:
        """Take these sessions over: each one's stored generation goes up by one, and writes
        from any store holding an older one are refused from now on. Returns the new ones."""
        ids = list(session_ids)
        if not ids:
            return {}
        gens = self._claim_script(keys=[_gen(s) for s in ids])
        got = dict(zip(ids, (int(g) for g in gens), strict=True))
        with self._lock:
            self._gens.update(got)
        return got

    def release(self, session_ids: Iterable[str]) -> None:
        """Forget what this store holds of these sessions (handed over): a later write of
        one is refused once its new owner has claimed it."""
        with self._lock:
            for s in session_ids:
                self._gens.pop(s, None)

    def load(self, session_ids: Iterable[str]) -> list[SessionRecord]:
        """The stored records of these sessions (those that have one), in the order asked;
        :class:`RecordError` naming a session whose record cannot be read back."""
        return self._read(list(session_ids))

    def take(self, session_ids: Iterable[str]) -> list[SessionRecord]:
        """A handoff's new owner: claim, then load (after the claim no stale write lands,
        so what is loaded is the last state the old owner wrote)."""
        ids = list(session_ids)
        self.claim(ids)
        return self.load(ids)

    # --- replica ids ---------------------------------------------------------------------
    def claim_replica(self, replica_id: str, token: str, ttl_s: float) -> bool:
        """``SET evap:replica:<id> <token> NX`` with an expiry of ``ttl_s``: whether this
        process now holds the id (two processes that start at once with one id: one wins)."""
        return bool(self._client.set(replica_key(replica_id), token, nx=True,
                                     px=max(1, int(ttl_s * 1000))))

    def refresh_replica(self, replica_id: str, token: str, ttl_s: float) -> bool:
        """Extend the claim if ``token`` holds it, or take it again if it lapsed; False if
        another token holds it."""
        return bool(self._refresh_claim(keys=[replica_key(replica_id)],
                                        args=[token, max(1, int(ttl_s * 1000))]))

    def release_replica(self, replica_id: str, token: str) -> bool:
        """Delete the claim if ``token`` still holds it (compared before the delete, in one
        script); whether it was deleted."""
        return bool(self._release_claim(keys=[replica_key(replica_id)], args=[token]))

    def stored_ids(self) -> set[str]:
        """The ids of the sessions the store holds a record of."""
        return {s.decode() for s in self._client.smembers(INDEX)}

    def has(self, session_id: str) -> bool:
        """Whether the store holds a record of this session."""
        return bool(self._client.sismember(INDEX, session_id))

    def superseded(self, session_ids: Iterable[str]) -> list[str]:
        """Those of these sessions whose stored generation is newer than the one this store
        holds (another replica claimed them since); their generations are forgotten, as after
        a refused write. A replica asks when it sees another owner of a session it holds,
        rather than learn it at its next write (which may come only with the next sample)."""
        ids = list(session_ids)
        if not ids:
            return []
        stored = self._client.mget([_gen(s) for s in ids])
        with self._lock:
            out = [s for s, g in zip(ids, stored, strict=True)
                   if s in self._gens and int(g or 0) > self._gens[s]]
            for s in out:
                self._gens.pop(s, None)
        return out

    def generation(self, session_id: str) -> int:
        """The generation this store holds for a session (0: never claimed)."""
        with self._lock:
            return self._gens.get(session_id, 0)

    def _read(self, ids: list[str]) -> list[SessionRecord]:
        pipe = self._client.pipeline(transaction=True)
        for sid in ids:
            pipe.hmget(_sess(sid), _FIELDS)
        out = []
        for sid, row in zip(ids, pipe.execute(), strict=True):
            if row[1] is None:  # no record
                continue
            tenant, backend, k, snap, digest, header, data = row
            if header is None or data is None or k is None or snap is None:
                raise RecordError(f"session {sid!r}: its hash lacks fields")
            try:
                k_i, snap_f = int(k), float(snap)
                header_s = header.decode()
            except (ValueError, UnicodeDecodeError) as exc:
                raise RecordError(f"session {sid!r}: {exc}") from None
            out.append(decode(sid, tenant.decode() if tenant is not None else None,
                              backend.decode(), k_i, snap_f,
                              digest.decode() if digest is not None else None, header_s, data))
        return out

    # --- writing -----------------------------------------------------------------------
    def write(self, records: list[SessionRecord], deleted: list[str],
              clean: bool = False) -> None:
        keys = [META, INDEX]
        args: list[str | bytes | int] = [str(SCHEMA_VERSION), "1" if clean else "0",
                                          repr(time.time()), len(deleted), TOMBSTONE_S]
        with self._lock:
            gens = dict(self._gens)
        for sid in deleted:
            keys += [_sess(sid), _gen(sid)]
            args += [sid, gens.get(sid, 0)]
        for r in paced(records):
            header, blob = encode(r)
            keys += [_sess(r.session_id), _gen(r.session_id)]
            args += [r.session_id, gens.get(r.session_id, 0), r.tenant or "", r.backend,
                     int(r.k), repr(float(r.snapshot_at)), r.model_digest or "", header, blob]
        try:
            out = self._write_script(keys=keys, args=args)
        except ResponseError as exc:  # the script failed: Redis rolled nothing forward
            raise RuntimeError(f"state store {self.description} refused the write: {exc}") \
                from None
        lost = int(out.pop())
        if lost:
            log.warning("state store %s had no %s (a Redis restarted without persistence, or "
                        "flushed?): the sessions not written since are not in it until they "
                        "change", self.description, META)
        refused = [s.decode() for s in out]
        if refused:
            with self._lock:
                for s in refused:
                    self._gens.pop(s, None)
            self.fenced_total += len(refused)
            self.last_fenced = refused
            log.warning("state store %s: %d sessions not written, another replica took them "
                        "over (a newer generation): %s", self.description, len(refused),
                        ", ".join(refused[:5]))
            if self.on_fenced is not None:
                self.on_fenced(refused)

    def close(self) -> None:
        self._client.close()


class _UnreadableError(Exception):
    """The store's content is the problem (what a reset may move aside)."""
