"""Sessions that outlive the process (SPEC 8): the session record, the store, the snapshots.

- :mod:`service.state.record`: a session's state as plain data (:class:`SessionRecord`) and
  its encoding (a JSON header and one blob of raw array bytes: floats round-trip bit for bit).
- :mod:`service.state.store`: the :class:`StateStore` interface every store implements, and
  ``open_store(url)`` (``EVAP_STATE``: ``sqlite:///PATH`` or ``off``). A shared store for
  replicas (Redis) is one more class behind the same interface.
- :mod:`service.state.sqlite`: the embedded store, one SQLite file in WAL mode.
- :mod:`service.state.snapshotter`: the periodic snapshots of the sessions that changed, taken
  on the event loop between rounds (copies) and written from a thread.

Imports numpy, sqlite3 and the core's plain modules; never a web or Zenoh layer.
"""
