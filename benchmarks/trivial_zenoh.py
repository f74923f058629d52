"""The Zenoh baseline of ``benchmarks.load``: a trivial estimator that parses each sample
message and publishes a constant estimate, so the service's Zenoh figures can be read against
what a Zenoh peer and Python alone give on the same machine at the same moment.

    python -m benchmarks.trivial_zenoh --listen tcp/127.0.0.1:7447

It subscribes to ``evap/*/samples`` (a peer listening on ``--listen``, multicast scouting off),
parses every payload with the service's own parser (:func:`service.wire.codec.parse_samples`)
and, in the subscriber's callback, puts ``{session_id, k, x_hat, x_std, backend, plant}`` on
``evap/<id>/x_hat`` through a publisher declared per key with blocking congestion control (k
counts the session's samples from 0, as the service's estimates do). No queue, no event loop,
no estimation: the ceiling of the way in and out.

It knows no sessions, only keys: it keeps the publishers of the ``--max-publishers`` keys
seen last and undeclares older ones, as the service undeclares those of closed sessions (with
every key's publisher kept, its rate fell by half within three runs of fresh sessions).
"""

from __future__ import annotations

import argparse
import json
import signal
import threading

import zenoh

from service.wire.codec import parse_samples
from service.zenoh.config import endpoint_is_loopback

X_HAT = [25.0, 49.743]  # the evaporator's nominal steady state, as benchmarks.trivial_app
X_STD = [1.0, 1.0]


class TrivialEstimator:
    """The subscriber callback and the per-session counters (one Zenoh callback thread at a
    time per subscriber: no lock needed)."""

    def __init__(self, z: zenoh.Session, max_publishers: int):
        self.z = z
        self.max_publishers = max_publishers
        self.k: dict[str, int] = {}
        self.pubs: dict[str, zenoh.Publisher] = {}  # insertion order: the oldest first

    def on_sample(self, sample: zenoh.Sample) -> None:
        sid = str(sample.key_expr).split("/")[1]
        got = parse_samples(sample.payload.to_bytes())
        pub = self.pubs.get(sid)
        if pub is None:
            if len(self.pubs) >= self.max_publishers:
                old = next(iter(self.pubs))
                self.pubs.pop(old).undeclare()
                self.k.pop(old, None)
            pub = self.pubs[sid] = self.z.declare_publisher(
                f"evap/{sid}/x_hat", congestion_control=zenoh.CongestionControl.BLOCK)
        for _ in range(len(got.U)):
            k = self.k.get(sid, 0)
            self.k[sid] = k + 1
            pub.put(json.dumps({"session_id": sid, "k": k, "x_hat": X_HAT, "x_std": X_STD,
                                "backend": "trivial", "plant": "evaporator"}))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.trivial_zenoh", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", required=True, help="a loopback endpoint, tcp/127.0.0.1:PORT")
    ap.add_argument("--max-publishers", type=int, default=64,
                    help="publishers kept, the newest keys' (default: %(default)s, the "
                         "sessions of one benchmarks.load run)")
    a = ap.parse_args(argv)
    if not endpoint_is_loopback(a.listen):
        ap.error(f"--listen {a.listen}: a baseline listens on loopback only")
    conf = zenoh.Config()  # as the service's peer: listen here, connect nowhere, no scouting
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([a.listen]))
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(conf) as z:
        est = TrivialEstimator(z, a.max_publishers)
        sub = z.declare_subscriber("evap/*/samples", est.on_sample)
        print("ready", flush=True)
        stop.wait()
        sub.undeclare()


if __name__ == "__main__":
    main()
