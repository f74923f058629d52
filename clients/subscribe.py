"""Print the service's estimates as they come: one JSON line per ``evap/*/x_hat`` message.

    python -m clients.subscribe                          # the default service on loopback
    python -m clients.subscribe --key 'evap/plant-7/x_hat' --errors --count 10

Connects as a Zenoh peer to ``--connect`` (default ``tcp/127.0.0.1:7447``, the service's
default listen endpoint), listens nowhere, multicast scouting off.

To a service that is a Zenoh router with users (``EVAP_ZENOH_MODE=router``,
``EVAP_ZENOH_USERS``): ``--mode client``, the credentials in ``EVAP_ZENOH_USER`` and
``EVAP_ZENOH_PASSWORD`` (never on the command line), and a key expression of the user's
own sessions, e.g. ``--key 'evap/acme.$*/x_hat'`` (access control refuses ``evap/*/x_hat``);
``--zenoh-config FILE`` for the rest (a TLS endpoint's ``root_ca_certificate``). This client
speaks Zenoh only: the REST key (``EVAP_API_KEY``) plays no part here.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import sys

import zenoh

from service.zenoh.config import client_config, from_file


def zenoh_login() -> dict[str, str | None]:
    """The Zenoh credentials of ``$EVAP_ZENOH_USER`` and ``$EVAP_ZENOH_PASSWORD`` (never the
    command line), as :func:`service.zenoh.config.client_config` takes them."""
    return {"user": os.environ.get("EVAP_ZENOH_USER"),
            "password": os.environ.get("EVAP_ZENOH_PASSWORD")}


def main(connect: list[str], keys: list[str], count: int | None, mode: str = "peer",
         config_file: str | None = None) -> None:
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    conf = client_config(connect, mode=mode, base=from_file(config_file), **zenoh_login())
    with zenoh.open(conf) as session:
        # The callback only queues (never blocks, never calls Zenoh); the main thread prints.
        subs = [session.declare_subscriber(
            k, lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes()))) for k in keys]
        print(f"subscribed to {', '.join(keys)} via {', '.join(connect)}", file=sys.stderr,
              flush=True)
        n = 0
        try:
            while count is None or n < count:
                key, payload = inbox.get()
                try:
                    msg = json.loads(payload)
                except ValueError:
                    msg = {"raw": payload.decode("utf-8", "replace")}
                print(json.dumps({"key": key, **msg}), flush=True)
                n += 1
        except KeyboardInterrupt:
            pass
        for s in subs:
            s.undeclare()


if __name__ == "__main__":
    ap = argparse.ArgumentParser(prog="python -m clients.subscribe", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447",
                    help="comma-separated Zenoh endpoints of the service (default: %(default)s)")
    ap.add_argument("--key", default="evap/*/x_hat", help="key expression (default: %(default)s)")
    ap.add_argument("--errors", action="store_true", help="also print evap/*/error messages")
    ap.add_argument("--count", type=int, default=None, help="exit after this many messages")
    ap.add_argument("--mode", choices=("peer", "client"), default="peer",
                    help="client: to a service that is the Zenoh router (default: %(default)s)")
    ap.add_argument("--zenoh-config", default=None, help="a Zenoh JSON5 file as the base config")
    a = ap.parse_args()
    errors = a.key.rsplit("/", 1)[0] + "/error" if a.key.endswith("/x_hat") else "evap/*/error"
    main([e.strip() for e in a.connect.split(",") if e.strip()],
         [a.key] + ([errors] if a.errors else []), a.count, a.mode, a.zenoh_config)
