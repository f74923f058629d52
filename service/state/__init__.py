"""Sessions that outlive the process (SPEC 8): the session record, the store, the snapshots.

The records are :mod:`service.core.record` (a session's state as plain data and its encoding).

- :func:`open_store` (here): ``EVAP_STATE`` (``sqlite:///PATH``, ``redis://HOST:PORT/DB`` or
  ``off``) -> a store.
- :mod:`service.state.store`: the :class:`StateStore` interface every store implements.
- :mod:`service.state.sqlite`: the embedded store, one SQLite file in WAL mode.
- :mod:`service.state.redis`: the store shared by replicas, a Redis server; writes fenced by a
  per-session generation so that a stale owner cannot overwrite its successor's snapshot.
- :mod:`service.state.snapshotter`: the periodic snapshots of the sessions that changed, taken
  on the event loop between rounds (copies) and written from a thread.

Imports numpy, sqlite3, the redis client and the core's plain modules; never a web or Zenoh layer.
"""

from __future__ import annotations

from pathlib import Path

from service.state.store import StateFileError, StateStore


def open_store(url: str, reset: bool = False) -> StateStore | None:
    """``EVAP_STATE`` -> a store: ``sqlite:///PATH`` (relative to the working directory;
    ``sqlite:////abs/path`` absolute), ``redis://HOST:PORT/DB`` (shared by replicas) or
    ``off`` (None)."""
    if url.strip().lower() in ("off", "none", ""):
        return None
    if url.startswith("sqlite:///"):
        from service.state.sqlite import SQLiteStore

        return SQLiteStore(Path(url[len("sqlite:///"):]), reset=reset)
    if url.startswith("redis://"):
        from service.state.redis import RedisStore

        return RedisStore(url, reset=reset)
    raise StateFileError(f"EVAP_STATE={url!r}: expected sqlite:///PATH, redis://HOST:PORT/DB "
                         "or off")
