"""The Zenoh router that replicas and plants connect to (SPEC 9): zenoh-python in router mode.

``python -m service.router --listen tcp/127.0.0.1:7447`` (the entry is :mod:`service.router`).
The router carries every ``evap/**`` message between its clients, and the replicas'
liveliness tokens: when a client's link closes (the process stopped or was killed) or
its lease lapses (the process froze, the network went), the router withdraws that
client's tokens from everyone else. Eclipse's ``zenohd`` with the same settings is
equivalent.

Always set here, whatever the ``--config`` file says: router mode, the ``--listen``
endpoints, no outgoing connections, multicast scouting off (it would leave loopback), and
timestamping on: the router stamps every sample it carries with one hybrid-logical-clock
time that every subscriber sees alike, so a replica that takes a session over can tell which
samples its previous owner had already applied (docs/cluster.md, handoff).
Everything else (users and passwords, access control, TLS certificates, the lease) comes
from the ``--config`` Zenoh JSON5 file, unchanged. Endpoints beyond loopback are refused
unless ``--allow-remote`` is given: such a router should also have users, ACL and TLS in
its config (SPEC 7).

The router's config is built by :func:`service.zenoh.config.router_config`.

May import Zenoh, :mod:`service.zenoh.config` and the standard library.
"""

from __future__ import annotations

import logging
import signal
import threading

import zenoh

from service.zenoh.config import RouterError

log = logging.getLogger("evap.router")

def run(conf: zenoh.Config, listen: list[str], stop: threading.Event | None = None) -> None:
    """Open the router and serve until SIGTERM or SIGINT (or ``stop`` is set)."""
    stop = stop or threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # e.g. the port is taken
        raise RouterError(f"cannot open the Zenoh router on {', '.join(listen)}: {exc}") from None
    with session:
        # One line on stdout once the router accepts clients (scripts and tests wait for it).
        print(f"router {session.zid()} listening on {', '.join(listen)}", flush=True)
        stop.wait()
        log.info("router %s stopping", session.zid())
