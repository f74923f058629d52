"""Sessions that outlive the process (SPEC 8): the session record, the store, the snapshots.

- :mod:`service.core.record`: a session's state as plain data (:class:`SessionRecord`) and
  its encoding (a JSON header and one blob of raw array bytes: floats round-trip bit for bit).
- :mod:`service.state.store`: the :class:`StateStore` interface every store implements, and
  ``open_store(url)`` (``EVAP_STATE``: ``sqlite:///PATH``, ``redis://HOST:PORT/DB`` or ``off``).
- :mod:`service.state.sqlite`: the embedded store, one SQLite file in WAL mode.
- :mod:`service.state.redis`: the store shared by replicas, a Redis server; writes fenced by a
  per-session generation so that a stale owner cannot overwrite its successor's snapshot.
- :mod:`service.state.snapshotter`: the periodic snapshots of the sessions that changed, taken
  on the event loop between rounds (copies) and written from a thread.

Imports numpy, sqlite3, the redis client and the core's plain modules; never a web or Zenoh layer.
"""
