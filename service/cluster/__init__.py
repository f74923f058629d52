"""Replicas behind a Zenoh router (SPEC 9): membership, ownership, the router.

- :mod:`.ownership`: which replica owns a session (rendezvous hashing; pure functions).
- :mod:`.membership`: the live replicas (Zenoh liveliness tokens ``evap/@replicas/<id>``),
  a view with an epoch; it answers :class:`service.placement.Placement` for the core.
- :mod:`.router`: ``python -m service.router``, a Zenoh router the replicas and plants
  connect to in client mode.

This package may import Zenoh, :mod:`service.placement` and the standard library; the core
(sessions, batching, backends, filters) never imports it: it sees only the placement
protocol. Forwarding and handoff, still to come, belong here too (docs/cluster.md).
"""
