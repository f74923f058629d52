"""A replica's membership alone, in a process of its own, for tests/test_cluster_membership.py.

``python tests/cluster_member.py --id a --connect tcp/127.0.0.1:PORT [--config FILE]``
connects to the router in client mode, joins (service.cluster.membership) and prints one
JSON line per view: ``{"id", "epoch", "members", "digest", "owners"}`` (``owners``: the owner
of sessions ``s0`` .. ``s<n-1>`` as this process's Membership says). A refusal prints
``{"error": ...}`` and exits 2. SIGTERM: the token is withdrawn, ``{"withdrawn": true}`` is
printed, the session closed, exit 0.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from service.cluster.membership import (  # noqa: E402
    ClusterError,
    Membership,
    View,
    open_client,
)
from service.zenoh.config import client_config  # noqa: E402


def emit(obj: dict) -> None:
    print(json.dumps(obj), flush=True)


async def main(args: argparse.Namespace) -> int:
    connect = [e for e in args.connect.split(",") if e]
    base = zenoh.Config.from_file(args.config) if args.config else None
    try:
        session = open_client(client_config(connect, base=base), connect)
    except ClusterError as exc:
        emit({"error": str(exc)})
        return 2
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    sids = [f"s{i}" for i in range(args.sessions)]

    def report(view: View, joined, left) -> None:
        emit({"id": args.id, "epoch": view.epoch, "members": sorted(view.members),
              "digest": view.digest, "owners": [member.owner(s) for s in sids]})

    with session:
        try:
            member = Membership(session, args.id, on_change=report)
            await member.start()
        except ClusterError as exc:
            emit({"error": str(exc)})
            return 2
        await stop.wait()
        await member.close()
        emit({"withdrawn": True})
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--id", required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--config")
    p.add_argument("--sessions", type=int, default=32)
    sys.exit(asyncio.run(main(p.parse_args())))
