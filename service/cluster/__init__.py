"""Replicas behind a Zenoh router (SPEC 9): membership, ownership, handoff, forwarding.

- :mod:`.ownership`: which replica owns a session (rendezvous hashing; pure functions).
- :mod:`.membership`: the live replicas (Zenoh liveliness tokens ``evap/@replicas/<id>``),
  a view with an epoch; it answers :class:`service.core.placement.Placement` for the core.
- :mod:`.zenoh_router`: the Zenoh router the replicas and plants connect to in client mode
  (its command is ``python -m service.router``).
- :mod:`.replica`: a replica's join, owner tokens, handoff and failover (through the Redis
  store); :mod:`.claim`: its id claimed in Redis.
- :mod:`.forwarding`: HTTP for another replica's session answered by its owner, through a
  narrow protocol of the replica; :mod:`.streams`: its event streams relayed.
- :mod:`.start`: the composition of a replica (session, replica, answering) for the app.

This package may import Zenoh, :mod:`service.core.placement` and the standard library, and the
core's modules each submodule names; the core (sessions, batching, backends, filters) never
imports it: it sees only the placement protocol (docs/cluster.md); only the app imports
this package.
"""
