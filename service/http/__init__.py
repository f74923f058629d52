"""The HTTP side of the service: every way in and out over HTTP, no session state.

- :mod:`.routes`: the FastAPI routers, one per resource, and their dependencies.
- :mod:`.fastpath`: ``POST /sessions/{id}/samples`` answered below FastAPI (the hot path).
- :mod:`.asgi`: reading a request body and sending a JSON answer in plain ASGI.
- :mod:`.samples`: the use case both of them call (apply a batch, answer its estimates).
- :mod:`.sse`: the live estimate streams of ``GET /sessions/{id}/events``.
- :mod:`.errors`: the core's exceptions mapped to status codes and JSON, once.

Imports the core, :mod:`service.wire`, :mod:`service.access`, fastapi and starlette; never
zenoh, the state stores or the cluster.
"""
