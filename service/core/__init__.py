"""The core: numpy samples in, estimates out, per session.

- :mod:`.sessions`: the session store, every session's life owned in one place;
  :mod:`.registry`: its lookups and tenancy; :mod:`.session`: one session's state;
  :mod:`.restore`: sessions brought back from their records; :mod:`.intake`: the gate a
  drain closes.
- :mod:`.batching`: the micro-batcher that steps many sessions' samples together, in order.
- :mod:`.backends`: a backend name and parameters -> a per-session streaming filter;
  :mod:`.swap`: the meta-filter's model swapped under load.
- :mod:`.placement`: where a session lives (this process, or a replica of a cluster).
- :mod:`.record`: a session's state as plain data, the form the state stores keep.
- :mod:`.tenancy`: session ids ``<tenant>.<name>`` and the lookups' scopes (SPEC 7).
- :mod:`.errors`: the one exception hierarchy; :mod:`.metrics`: the Prometheus metrics;
  :mod:`.exit_signals`: code run on SIGTERM and SIGINT.

Imports numpy, torch (through :mod:`filters`), :mod:`plants`, :mod:`service.settings` and
itself; never fastapi, zenoh, the state stores or the cluster: the ways in and out import
the core, not the other way round.
"""
