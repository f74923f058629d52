"""The service's Zenoh side: samples in on ``evap/*/samples``, estimates out.

- :mod:`.config`: every ``zenoh.Config`` the project builds (the service's peer or client,
  the router, the replicas' membership, the clients'), multicast scouting off by default.
- :mod:`.bridge`: the subscriber that turns payloads into samples for the core.
- :mod:`.publisher`: one thread publishing estimates and errors, every loss reported.
- :mod:`.access`: the users file (Zenoh usrpwd) and the access control the service
  installs when it is the plants' router.

Imports zenoh, the core and :mod:`service.wire`; never the HTTP side or the cluster.
"""
