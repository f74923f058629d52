"""Stream one experiment of a test set into the service and print the running RMSE.

    python -m clients.replay --test-set test.npz --instance 3 --via http --rate 50
    python -m clients.replay --test-set test.npz --instance 3 --via zenoh --rate 0 \\
        --backend ekf --oracle

Reads the experiment-set format of SPEC 4 (``.npz``, no pickles), creates a session
(``--backend``; ``--oracle`` gives an EKF the instance's true parameters), sends the samples
at ``--rate`` Hz (0: as fast as the service answers) over HTTP or Zenoh, and prints, every
``--every`` samples, the RMSE so far of ``x_hat[k|k]`` against the true state ``x`` (and the
noiseless one). The last line is a JSON summary.

It says the session's dashboard URL first (on stderr: stdout stays the RMSE lines and the
summary); ``--open`` opens it in a browser and keeps the session after the replay (``--keep``)
so the page still shows it:

    python -m clients.replay --test-set test.npz --rate 10 --open

A service with access keys takes the key from ``EVAP_API_KEY`` (never the command line);
the session's id is then ``<tenant>.replay-...``. Over Zenoh to a service that is the router
with users: ``--zenoh-mode client`` and ``EVAP_ZENOH_USER`` / ``EVAP_ZENOH_PASSWORD``.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time
import uuid
import webbrowser

import numpy as np

from clients.client import DEFAULT_URL, EvapClient

PARAM_NAMES = ("a", "b", "c", "d", "e", "phi", "gamma", "h", "M", "C", "UA2", "Cp", "lam",
               "lams", "F1", "X1", "F3", "T1", "T200")


def load_instance(path: str, i: int) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as f:
        n = f["u"].shape[0]
        if not 0 <= i < n:
            raise SystemExit(f"--instance {i} out of range: the set has {n} experiments")
        return {k: f[k][i] for k in ("u", "y", "x", "x_noiseless", "params")}


class RunningRMSE:
    """Per-state RMSE of the estimates so far against one or more references (T, 2)."""

    def __init__(self, **refs: np.ndarray):
        self.refs = refs
        self.sq = {name: np.zeros(2) for name in refs}
        self.n = 0

    def add(self, k: int, x_hat) -> None:
        for name, ref in self.refs.items():
            self.sq[name] += (np.asarray(x_hat) - ref[k]) ** 2
        self.n += 1

    def value(self) -> dict[str, list[float]]:
        return {name: np.sqrt(sq / max(self.n, 1)).tolist() for name, sq in self.sq.items()}


class Pacer:
    """Hold a send rate of ``rate`` Hz (0: no pacing)."""

    def __init__(self, rate: float):
        self.period = 1.0 / rate if rate > 0 else 0.0
        self.next = time.monotonic()

    def wait(self) -> None:
        if self.period:
            self.next += self.period
            time.sleep(max(0.0, self.next - time.monotonic()))


def _report(k: int, est: dict, rmse: RunningRMSE, every: int, T: int) -> None:
    if (k + 1) % every == 0 or k == T - 1:
        r = rmse.value()
        print(f"k={k} x_hat=({est['x_hat'][0]:8.3f}, {est['x_hat'][1]:8.3f})  "
              f"rmse x=({r['x'][0]:.3f}, {r['x'][1]:.3f})  "
              f"x_noiseless=({r['x_noiseless'][0]:.3f}, {r['x_noiseless'][1]:.3f})", flush=True)


def via_http(c: EvapClient, sid: str, data: dict, rate: float, every: int,
             rmse: RunningRMSE) -> None:
    pacer, T = Pacer(rate), len(data["u"])
    for k in range(T):
        est = c.post(sid, data["u"][k], data["y"][k])
        rmse.add(est["k"], est["x_hat"])
        _report(est["k"], est, rmse, every, T)
        pacer.wait()


def via_zenoh(c: EvapClient, connect: list[str], sid: str, data: dict, rate: float,
              every: int, rmse: RunningRMSE, timeout: float, mode: str = "peer",
              config_file: str | None = None) -> None:
    import zenoh

    from clients.subscribe import zenoh_login
    from service.zenoh.config import client_config, from_file

    inbox: queue.SimpleQueue = queue.SimpleQueue()
    T = len(data["u"])
    conf = client_config(connect, mode=mode, base=from_file(config_file), **zenoh_login())
    with zenoh.open(conf) as session:
        # Subscribers for evap/<sid>/x_hat, evap/<sid>/error and the probe session's (one
        # per topic: a service's access control grants x_hat and error, not evap/<sid>/*).
        subs = [session.declare_subscriber(
            f"evap/{sid}$*/{topic}", lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes())))
            for topic in ("x_hat", "error")]
        # Blocking congestion control: Zenoh's default (drop) lets a congested link, at a
        # router or the service, drop a sample, and the estimates then skip one.
        pub = session.declare_publisher(f"evap/{sid}/samples",
                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        deadline = time.monotonic() + timeout
        # The service drops what it publishes before it knows our subscriber: feed a probe
        # session over HTTP until one of its estimates reaches us, then stream for real.
        probe = c.create("ekf", session_id=f"{sid}-probe")["session_id"]
        seen = False
        while not seen:
            if time.monotonic() > deadline:
                raise SystemExit(f"no estimates from the service via Zenoh {connect}")
            c.post(probe, data["u"][0], data["y"][0])
            try:
                while not seen:
                    key, _ = inbox.get(timeout=0.2)
                    seen = key == f"evap/{probe}/x_hat"
            except queue.Empty:
                pass
        c.delete(probe)
        while not pub.matching_status.matching:  # the service's subscriber is known
            if time.monotonic() > deadline:
                raise SystemExit(f"no Zenoh subscriber for evap/{sid}/samples via {connect}")
            time.sleep(0.01)
        pacer, received = Pacer(rate), 0

        def drain(block_s: float) -> None:
            nonlocal received
            try:
                while True:
                    key, payload = inbox.get(timeout=block_s)
                    block_s = 0.0
                    if key == f"evap/{sid}/error":
                        msg = json.loads(payload)
                        print(f"error: {msg.get('error')}: {msg.get('detail')}", file=sys.stderr)
                        received += 1  # a refused sample gets no estimate
                    elif key == f"evap/{sid}/x_hat":
                        msg = json.loads(payload)
                        rmse.add(msg["k"], msg["x_hat"])
                        _report(msg["k"], msg, rmse, every, T)
                        received += 1
            except queue.Empty:
                pass

        for k in range(T):
            pub.put(json.dumps({"u": data["u"][k].tolist(), "y": data["y"][k].tolist()}))
            drain(0.0)
            pacer.wait()
        deadline = time.monotonic() + timeout
        while received < T and time.monotonic() < deadline:
            drain(0.1)
        for sub in subs:
            sub.undeclare()
        pub.undeclare()
        if received < T:
            raise SystemExit(f"only {received} of {T} estimates came back within {timeout} s")


def dashboard_url(url: str, sid: str) -> str:
    return f"{url.rstrip('/')}/dashboard/sessions/{sid}"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m clients.replay", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--test-set", required=True, help="experiment set (.npz, SPEC 4)")
    ap.add_argument("--instance", type=int, default=0, help="experiment index (default 0)")
    ap.add_argument("--via", choices=("http", "zenoh"), default="http")
    ap.add_argument("--rate", type=float, default=0.0, help="samples per second; 0: no pacing")
    ap.add_argument("--url", default=DEFAULT_URL, help="service URL (default: %(default)s)")
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447",
                    help="Zenoh endpoints of the service, comma-separated (default: %(default)s)")
    ap.add_argument("--backend", default=None,
                    help="meta_filter, ekf or ekf_augmented (default: the service's default)")
    ap.add_argument("--oracle", action="store_true",
                    help="give the EKF backends the instance's true parameters")
    ap.add_argument("--every", type=int, default=50, help="print every N samples")
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds to wait on Zenoh")
    ap.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                    help="client: to a service that is the Zenoh router (default: %(default)s)")
    ap.add_argument("--zenoh-config", default=None, help="a Zenoh JSON5 file as the base config")
    ap.add_argument("--open", action="store_true",
                    help="open the session's dashboard page in a browser (implies --keep)")
    ap.add_argument("--keep", action="store_true",
                    help="keep the session open after the replay (default: delete it)")
    a = ap.parse_args(argv)

    data = load_instance(a.test_set, a.instance)
    rmse = RunningRMSE(x=data["x"], x_noiseless=data["x_noiseless"])
    params = dict(zip(PARAM_NAMES, data["params"].tolist(), strict=True)) if a.oracle else None
    sid = f"replay-{uuid.uuid4().hex[:12]}"
    with EvapClient(a.url) as c:
        # The session is created over HTTP in both cases, so its backend is what was asked for.
        info = c.create(a.backend, params, sid)
        sid = info["session_id"]  # with keys: <tenant>.<sid>
        page = dashboard_url(a.url, sid)
        print(f"dashboard: {page}", file=sys.stderr, flush=True)
        if a.open:
            webbrowser.open(page)
        t0 = time.perf_counter()
        if a.via == "http":
            via_http(c, sid, data, a.rate, a.every, rmse)
        else:
            via_zenoh(c, [e.strip() for e in a.connect.split(",") if e.strip()], sid, data,
                      a.rate, a.every, rmse, a.timeout, a.zenoh_mode, a.zenoh_config)
        elapsed = time.perf_counter() - t0
        if not (a.keep or a.open):
            c.delete(sid)
    summary = {"session_id": sid, "backend": info["backend"], "via": a.via, "dashboard": page,
               "instance": a.instance, "samples": rmse.n, "seconds": elapsed,
               "rmse": rmse.value()}
    print(json.dumps(summary), flush=True)
    return summary


if __name__ == "__main__":
    main()
