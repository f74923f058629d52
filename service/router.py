"""``python -m service.router``: the Zenoh router of a multi-replica deployment (SPEC 9).

A thin entry: the arguments here, the logic in :mod:`service.cluster.zenoh_router`.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from service.cluster.zenoh_router import run
from service.logs import stderr_handler
from service.zenoh.config import RouterError, router_config

DESCRIPTION = """\
Run a Zenoh router (zenoh-python in router mode) for replicas of the service and for plants.
Start it first; then start each replica with EVAP_REPLICA_ID=<id>, EVAP_ZENOH_MODE=client
and EVAP_ZENOH_CONNECT=<one of the --listen endpoints>, and point the plants at it too.
Multicast scouting is always off and the router connects nowhere; it only listens.
Prints one line, 'router <zid> listening on ...', when it accepts clients; stops on
SIGTERM or Ctrl-C (the clients' liveliness tokens go with it).
"""

EPILOG = """\
examples:
  python -m service.router --listen tcp/127.0.0.1:7447
  python -m service.router --listen tcp/127.0.0.1:7447,tcp/[::1]:7447 --config router.json5

The --config file is a Zenoh JSON5 config passed through unchanged, except for mode,
listen and connect endpoints and multicast scouting, which this command sets. Put users
and passwords (transport/auth/usrpwd), access control (access_control) and TLS
(transport/link/tls) there, and the lease (transport/link/tx/lease, in ms): how long a
replica that froze keeps its liveliness token before the others see it gone.
"""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m service.router", description=DESCRIPTION, epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", metavar="ENDPOINT[,ENDPOINT]",
                   help="comma-separated Zenoh endpoints to listen on "
                   "(default: tcp/127.0.0.1:7447)")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="Zenoh JSON5 config: users, access control, TLS, lease")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow endpoints beyond loopback (refused otherwise); give such a "
                   "router users, access control and TLS in --config")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.add_argument("--log-format", default=os.environ.get("EVAP_LOG_FORMAT", "text").lower(),
                   choices=["text", "json"],
                   help="json: one object a line, as the service's EVAP_LOG_FORMAT=json "
                   "(default: $EVAP_LOG_FORMAT, else text)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), handlers=[stderr_handler(args.log_format)])
    listen = [e.strip() for e in args.listen.split(",") if e.strip()]
    try:
        run(router_config(listen, args.config, allow_remote=args.allow_remote), listen)
    except RouterError as exc:
        print(f"service.router: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
