"""Print the service's estimates as they come: one JSON line per ``evap/*/x_hat`` message.

    python -m clients.subscribe                          # the default service on loopback
    python -m clients.subscribe --key 'evap/plant-7/x_hat' --errors --count 10

Connects as a Zenoh peer to ``--connect`` (default ``tcp/127.0.0.1:7447``, the service's
default listen endpoint), listens nowhere, multicast scouting off.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys

import zenoh


def peer_config(connect: list[str], multicast: bool = False) -> zenoh.Config:
    """A peer that connects to ``connect`` only: no listening socket, no multicast."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    return conf


def main(connect: list[str], keys: list[str], count: int | None) -> None:
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    with zenoh.open(peer_config(connect)) as session:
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
    a = ap.parse_args()
    main([e.strip() for e in a.connect.split(",") if e.strip()],
         [a.key] + (["evap/*/error"] if a.errors else []), a.count)
