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

May import Zenoh and the standard library only.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import signal
import threading
from pathlib import Path

import zenoh

log = logging.getLogger("evap.router")

LOCAL_PROTOCOLS = {"unixsock-stream", "unixpipe", "vsock"}  # never leave the machine
IP_PROTOCOLS = {"tcp", "udp", "tls", "quic", "ws"}


class RouterError(Exception):
    """The router cannot start as asked; the message says what to change."""


def endpoint_is_loopback(endpoint: str) -> bool:
    """``tcp/127.0.0.1:7447``, ``tls/localhost:7447``, ``tcp/[::1]:7447`` -> True; an endpoint
    naming any other host, or a protocol that is not known to stay local, -> False."""
    proto, _, rest = endpoint.partition("/")
    if proto in LOCAL_PROTOCOLS:
        return True
    if proto not in IP_PROTOCOLS:
        return False
    address = rest.split("?", 1)[0].split("#", 1)[0]  # drop metadata and config
    host = address.rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve anywhere
        return False


def router_config(listen: list[str], config_file: Path | None = None, *,
                  allow_remote: bool = False) -> zenoh.Config:
    """The router's Zenoh config: ``config_file`` (if any) as the base, then router mode, the
    ``listen`` endpoints, no connect endpoints, multicast scouting off."""
    if not listen:
        raise RouterError("no listen endpoint: give --listen tcp/127.0.0.1:7447 (for example)")
    remote = [e for e in listen if not endpoint_is_loopback(e)]
    if remote and not allow_remote:
        raise RouterError(
            f"refusing to listen beyond loopback on {', '.join(remote)}: give --allow-remote, "
            "and users, access control and TLS in the --config file")
    if config_file is not None:
        if not config_file.is_file():
            raise RouterError(f"no Zenoh config file at {config_file}")
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # zenoh.ZError: the message says where the file is wrong
            raise RouterError(f"cannot read the Zenoh config {config_file}: {exc}") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("timestamping/enabled", "true")
    return conf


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
