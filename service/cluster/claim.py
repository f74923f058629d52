"""A replica's claim of its id in the shared Redis store: two processes started at the same
instant with one ``EVAP_REPLICA_ID`` both pass the liveliness check (neither token exists
yet); the claim lets exactly one of them start.

:class:`IdClaim` (``acquire`` before the replica declares anything in Zenoh): ``SET
evap:replica:<id> <token> NX PX <ttl>`` with a random token. If another process holds the id,
it retries until ``CLAIM_TTL_S`` + ``CLAIM_EVERY_S`` have passed: the claim of a process that
died without releasing it (SIGKILL) lapses within ``CLAIM_TTL_S``, so a restart under the same
id waits at most that; a live holder refreshes its claim every ``CLAIM_EVERY_S`` and the
newcomer is refused (:class:`DuplicateReplicaError`, saying what to do). While the replica
runs, a thread of its own (not the event loop, which may be busy for a while) refreshes the
claim; a refresh that finds another token means the id is another process's now (this
replica's claim lapsed: the process was frozen, or Redis unreachable, for ``CLAIM_TTL_S``, and
another process started with the id meanwhile): it is logged and ``on_lost`` is called, once
(the replica stops itself: of two processes with one id, the one that lost the claim goes).
``release`` (graceful stop) deletes the claim only if the token is still ours (compared in one
Lua script), so the process that lost it never deletes the other's.

May import the Redis client's errors, the Redis store and :mod:`.membership`'s errors;
the core never imports it.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from redis.exceptions import RedisError

from service.cluster.membership import ClusterError, DuplicateReplicaError

if TYPE_CHECKING:
    from service.state.redis import RedisStore

log = logging.getLogger("evap.cluster")

CLAIM_TTL_S = 5.0  # a claim nobody refreshes lapses after this
CLAIM_EVERY_S = 1.0  # the holder refreshes it this often


class IdClaim:
    def __init__(self, store: RedisStore, replica_id: str, ttl_s: float = CLAIM_TTL_S,
                 every_s: float = CLAIM_EVERY_S, on_lost: Callable[[], None] | None = None):
        self.store, self.replica_id = store, replica_id
        self.ttl_s, self.every_s = ttl_s, every_s
        self.on_lost = on_lost  # called once, from the refresh thread, when another holds it
        self.token = secrets.token_hex(16)
        self.held = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def acquire(self) -> None:
        """Blocking (run it off the loop): hold the id, or :class:`DuplicateReplicaError`
        once a live holder has kept it for longer than a dead one's claim could last."""
        from service.state.redis import replica_key

        deadline = time.monotonic() + self.ttl_s + self.every_s
        while not self._try():
            if time.monotonic() > deadline:
                raise DuplicateReplicaError(
                    f"replica id {self.replica_id!r} is already live (another process holds "
                    f"its claim {replica_key(self.replica_id)} in the state store "
                    f"{self.store.description} and refreshed it for {self.ttl_s:g} s): give "
                    "each replica its own EVAP_REPLICA_ID, or stop the other one first")
            time.sleep(min(0.25, self.every_s))
        self.held = True

    def _try(self) -> bool:
        try:
            return self.store.claim_replica(self.replica_id, self.token, self.ttl_s)
        except RedisError as exc:
            raise ClusterError(f"cannot claim replica id {self.replica_id!r} in the state store "
                               f"{self.store.description} ({exc}): check that Redis answers"
                               ) from None

    def start(self) -> None:
        """Refresh the claim from a thread of its own until :meth:`release`."""
        self._thread = threading.Thread(target=self._refresh_forever, daemon=True,
                                        name=f"evap-claim-{self.replica_id}")
        self._thread.start()

    def _refresh_forever(self) -> None:
        failing = False
        while not self._stop.wait(self.every_s):
            try:
                ok = self.store.refresh_replica(self.replica_id, self.token, self.ttl_s)
            except Exception as exc:  # Redis away: retried; the claim lapses after the ttl
                if not failing:
                    log.error("replica %s: cannot refresh its id's claim (%s); retrying",
                              self.replica_id, exc)
                failing = True
                continue
            failing = False
            if not ok:
                self.held = False  # nothing to release (the script would refuse anyway)
                log.error("replica %s: another process holds this replica id's claim now (ours "
                          "lapsed): two processes run with one EVAP_REPLICA_ID; %s",
                          self.replica_id, "this one stops" if self.on_lost else "stop one")
                if self.on_lost is not None:
                    self.on_lost()
                return

    def release(self) -> None:
        """Blocking: stop refreshing, then delete the claim if it is still ours."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(self.every_s + 5.0)
            self._thread = None
        if self.held:
            self.held = False
            try:
                self.store.release_replica(self.replica_id, self.token)
            except Exception as exc:  # it lapses after the ttl anyway
                log.warning("replica %s: could not release its id's claim (%s); it lapses in "
                            "%g s", self.replica_id, exc, self.ttl_s)
