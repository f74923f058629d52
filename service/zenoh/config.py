"""Every ``zenoh.Config`` the project builds, in one place.

- :func:`service_config`: the service's own session (``EVAP_ZENOH_*``), peer by default.
- :func:`client_config`: a participant that connects and never listens: a replica, a plant,
  the clients (``clients.subscribe``, ``clients.replay``, the OPC UA bridge).
- :func:`router_config`: ``python -m service.router``'s router.

Multicast scouting is off unless a setting turns it on (it would leave loopback); a base
JSON5 file, where one is given, supplies everything these functions do not set.

Imports zenoh, :mod:`service.zenoh.access` (users and access control) and the settings.
"""

from __future__ import annotations

import ipaddress
import json
from pathlib import Path

import zenoh

from service.settings import Settings
from service.zenoh.access import acl_config, read_users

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


def client_config(connect: list[str], *, mode: str = "client", base: zenoh.Config | None = None,
                  multicast: bool = False, user: str | None = None,
                  password: str | None = None,
                  retry_s: tuple[float, float] | None = None) -> zenoh.Config:
    """A participant that connects to ``connect`` only: ``mode`` (``client``, or ``peer``),
    no listen endpoints, multicast scouting off unless ``multicast``; with ``user``, Zenoh
    usrpwd credentials; with ``retry_s = (first, longest)``, a lost link is connected again
    by Zenoh itself, the wait doubling from ``first`` to ``longest`` seconds, and an open that
    reaches nobody does not fail. ``base`` (a config read from a file) supplies the rest."""
    conf = base or zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    if user:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password or ""))
    if retry_s is not None:
        conf.insert_json5("connect/exit_on_failure", "false")
        conf.insert_json5("connect/retry", json.dumps({
            "period_init_ms": int(1000 * retry_s[0]), "period_max_ms": int(1000 * retry_s[1]),
            "period_increase_factor": 2}))
    return conf


def from_file(path: str | Path | None) -> zenoh.Config | None:
    """The Zenoh JSON5 file at ``path`` as a base config, or None without one."""
    return None if path is None else zenoh.Config.from_file(str(path))


def service_config(settings: Settings) -> zenoh.Config:
    """The Zenoh config: ``EVAP_ZENOH_CONFIG`` (if any) as the base, then mode, listen and
    connect endpoints and multicast scouting from the settings, always (their defaults keep
    everything on loopback, multicast off); with ``EVAP_ZENOH_USERS``, the users file as the
    usrpwd dictionary and the access control of :mod:`service.zenoh.access` (it replaces any
    in the base file). A malformed users file raises :class:`UsersFileError`."""
    conf = from_file(settings.zenoh_config) or zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.zenoh_mode))
    conf.insert_json5("listen/endpoints", json.dumps(settings.listen_endpoints))
    conf.insert_json5("connect/endpoints", json.dumps(settings.connect_endpoints))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.zenoh_multicast))
    if settings.zenoh_users is not None:
        users = read_users(settings.zenoh_users)
        conf.insert_json5("transport/auth/usrpwd/dictionary_file",
                          json.dumps(str(Path(settings.zenoh_users).resolve())))
        conf.insert_json5("access_control", json.dumps(acl_config(users)))
    return conf
