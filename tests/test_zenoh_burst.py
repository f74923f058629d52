"""Bursts over Zenoh: no estimate is lost silently.

A real peer on loopback publishes every sample of many sessions at once (blocking congestion
control on its side) while its subscriber stalls, so the service's link to it congests: the
TCP buffers on both ends are small (``so_sndbuf`` in the service's Zenoh config file,
``so_rcvbuf`` in the peer's) and the subscriber's first callback waits ``STALL_S``. With
Zenoh's default congestion control for a put (drop when the transmission queue stays full)
the service lost thousands of the estimates of such a burst; every one must come back, in
order, equal to the filter run directly. When the service's own queue is too small, what it
could not queue is reported, per session, on ``evap/<id>/error``: received + reported = sent.
"""

from __future__ import annotations

import json
import queue
import threading
import time

import httpx
import numpy as np
import pytest
import zenoh
from conftest import experiments, reference_estimates, wait_for, zenoh_config

N_SESSIONS, T = 16, 200
# The subscriber's stall: a loop blocked on the congested link would answer /healthz only
# after it; a loop that is not answers within a quarter of it (the burst it works through
# meanwhile shares two cores with the other tests).
STALL_S = 4.0
SMALL_BUFFERS = "{ transport: { link: { tcp: { so_sndbuf: 4096 } } } }\n"


@pytest.fixture(scope="module")
def zenoh_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("zenoh") / "small-buffers.json5"
    path.write_text(SMALL_BUFFERS)
    return path


@pytest.fixture(scope="module")
def data():
    return experiments(N_SESSIONS, T, seed=21)


def burst(server, data, stall_s: float = STALL_S) -> tuple[list[str], dict, dict, float]:
    """Fresh EKF sessions over REST, every sample published at once by a peer whose
    subscriber stalls ``stall_s`` meanwhile; returns the ids and, per session, the estimates
    and the error messages that came back (in arrival order), and the slowest answer to
    ``GET /healthz`` during the stall [s]."""
    conf = zenoh_config([server.zenoh_endpoint])
    conf.insert_json5("transport/link/tcp/so_rcvbuf", "4096")
    with zenoh.open(conf) as z, httpx.Client(base_url=server.url, timeout=30.0) as http:
        probe = http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
        ids = [http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
               for _ in range(N_SESSIONS)]
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        release, probed = threading.Event(), threading.Event()

        def on_message(s) -> None:  # a Zenoh thread: blocking here stalls the link
            key = str(s.key_expr)
            if key.startswith(f"evap/{probe}/"):
                probed.set()
            elif release.wait(timeout=30.0):
                inbox.put((key, json.loads(s.payload.to_bytes())))

        subs = [z.declare_subscriber(f"evap/*/{topic}", on_message) for topic in ("x_hat", "error")]
        # The service publishes only once it knows our subscriber: probe over HTTP.
        wait_for(lambda: http.post(f"/sessions/{probe}/samples",
                                   json={"u": [191.7, 215.9], "y": [49.7]})
                 and probed.wait(0.2), what="the service to see our subscriber")
        pubs = [z.declare_publisher(f"evap/{sid}/samples",
                                    congestion_control=zenoh.CongestionControl.BLOCK)
                for sid in ids]
        wait_for(lambda: all(p.matching_status.matching for p in pubs), what="matching")
        for k in range(T):  # every sample of every session, no waiting
            for i, pub in enumerate(pubs):
                pub.put(json.dumps({"u": data["u"][i, k].tolist(),
                                    "y": data["y"][i, k].tolist()}))
        # The subscriber stalls meanwhile: the link congests. The service must stay
        # responsive (its event loop never waits on the congested network for long).
        slowest, end = 0.0, time.monotonic() + stall_s
        while time.monotonic() < end:
            t0 = time.monotonic()
            http.get("/healthz").raise_for_status()
            slowest = max(slowest, time.monotonic() - t0)
            time.sleep(0.05)
        release.set()
        estimates: dict[str, list] = {sid: [] for sid in ids}
        errors: dict[str, list] = {sid: [] for sid in ids}
        while True:
            try:
                key, msg = inbox.get(timeout=3.0)  # quiet for 3 s: what comes has come
            except queue.Empty:
                break
            _, sid, topic = key.split("/")
            if sid in estimates:
                (estimates if topic == "x_hat" else errors)[sid].append(msg)
        for sub in subs:
            sub.undeclare()
        for sid in [probe, *ids]:
            http.delete(f"/sessions/{sid}")
    return ids, estimates, errors, slowest


@pytest.fixture(scope="module")
def congested(serve, zenoh_file):
    return serve(EVAP_ZENOH="on", EVAP_ZENOH_CONFIG=str(zenoh_file))


@pytest.mark.parametrize("run", range(3))
def test_burst_into_a_congested_link_loses_nothing(congested, data, run):
    ids, estimates, errors, slowest = burst(congested, data)
    # A loop blocked on the congested link would answer only after the stall.
    assert slowest < STALL_S / 4, f"/healthz took {slowest:.2f} s while the link was congested"
    assert {sid: len(e) for sid, e in estimates.items()} == dict.fromkeys(ids, T)
    assert all(e == [] for e in errors.values())
    for sid in ids:
        assert [m["k"] for m in estimates[sid]] == list(range(T)), sid  # in order
    # each session's estimates are its own filter's, run directly on its samples
    for i in (0, N_SESSIONS - 1):
        ref_x, _ = reference_estimates("ekf", None, data["u"][i], data["y"][i])
        np.testing.assert_allclose([m["x_hat"] for m in estimates[ids[i]]], ref_x,
                                   rtol=1e-12, atol=1e-9)


@pytest.fixture(scope="module")
def small_queue(serve, zenoh_file):
    # Room for a fraction of a burst in the inbox and in the publication queue.
    return serve(EVAP_ZENOH="on", EVAP_ZENOH_CONFIG=str(zenoh_file), EVAP_ZENOH_QUEUE="500")


def test_what_cannot_be_queued_is_reported_per_session(small_queue, data):
    ids, estimates, errors, _ = burst(small_queue, data)
    received = sum(len(e) for e in estimates.values())
    assert received < N_SESSIONS * T  # the queues did overflow: the test can fail
    for sid in ids:
        ks = [m["k"] for m in estimates[sid]]
        assert ks == sorted(ks) and len(set(ks)) == len(ks)  # what came is in order
        reported = sum(m["n_lost"] for m in errors[sid])
        assert {m["error"] for m in errors[sid]} <= {"publish_queue_full", "inbox_full"}
        assert len(ks) + reported == T, sid  # every loss is accounted for, per session
