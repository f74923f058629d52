"""``GET /sessions/{id}/events`` on a real uvicorn with Zenoh peers on loopback: one event per
estimate, in order, whichever transport brought the sample, the same JSON as on Zenoh; a
stalled reader loses the oldest events (counted, and told) without holding anyone up; readers
are forgotten on disconnect, and streams end when their session goes."""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest
from conftest import (
    experiments,
    messages_on,
    metric,
    sample_publisher,
    start_server,
    wait_for,
    zenoh_peer,
)
from sse_client import SSEReader

from filters.ekf import EKF

QUEUE = 1000  # events per reader: one batch of samples (below the default 1024)
MAX_READERS = 6


@pytest.fixture(scope="module")
def server(serve):
    return serve(EVAP_ZENOH="on", EVAP_DEFAULT_BACKEND="ekf", EVAP_EVENTS_QUEUE=str(QUEUE),
                 EVAP_MAX_EVENT_READERS=str(MAX_READERS))


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        yield c


def events_url(server, sid: str, query: str = "") -> str:
    return f"{server.url}/sessions/{sid}/events{query}"


def readers(http: httpx.Client) -> float:
    return metric(http.get("/metrics").text, "evap_event_readers")


def sample(data: dict, k: int) -> dict:
    return {"u": data["u"][0, k].tolist(), "y": data["y"][0, k].tolist()}


@pytest.fixture(scope="module")
def peer(server):
    with zenoh_peer(server) as p:
        yield p


def zenoh_messages(inbox, sid: str, n: int) -> list[dict]:
    return messages_on(inbox, f"evap/{sid}/x_hat", n)


def test_unknown_and_deleted_sessions_are_404(server, http):
    r = SSEReader(events_url(server, "ev-nobody"))
    assert r.status == 404 and json.loads(r.body)["error"] == "unknown_session"
    http.post("/sessions", json={"backend": "ekf", "session_id": "ev-gone"})
    http.delete("/sessions/ev-gone")
    r = SSEReader(events_url(server, "ev-gone"))
    assert r.status == 404 and json.loads(r.body)["error"] == "unknown_session"
    http.post("/sessions", json={"backend": "ekf", "session_id": "ev-query"})
    r = http.get("/sessions/ev-query/events", params={"with_sample": "maybe"})
    assert r.status_code == 422 and r.json()["error"] == "invalid_input"


def test_one_event_per_estimate_in_order_across_transports_as_on_zenoh(server, http, peer):
    session, inbox = peer
    sid, n = "ev-mixed", 40
    data = experiments(1, n + 10, seed=31)
    http.post("/sessions", json={"backend": "ekf", "session_id": sid})
    reader = SSEReader(events_url(server, sid))
    assert reader.status == 200 and reader.headers["content-type"].startswith("text/event-stream")
    pub = sample_publisher(session, f"evap/{sid}/samples")
    wait_for(lambda: pub.matching_status.matching, what="the service's subscriber")
    from_zenoh = []
    for k in range(n):  # alternate transports, each sample after the previous estimate
        if k % 2:
            http.post(f"/sessions/{sid}/samples", json=sample(data, k))
        else:
            pub.put(json.dumps(sample(data, k)))
        from_zenoh += zenoh_messages(inbox, sid, 1)
    batch = http.post(f"/sessions/{sid}/samples",
                      json={"samples": [sample(data, k) for k in range(n, n + 10)]}).json()
    from_zenoh += zenoh_messages(inbox, sid, 10)
    got = reader.take(n + 10)
    assert [e.data["k"] for e in got] == list(range(n + 10))
    assert [e.id for e in got] == [str(k) for k in range(n + 10)]
    assert [e.data for e in got] == from_zenoh  # the very JSON published on Zenoh
    assert [e.data["x_hat"] for e in got[n:]] == [e["x_hat"] for e in batch["estimates"]]
    assert "in_support" not in got[0].data  # an EKF carries the plant model
    time.sleep(0.3)
    assert reader.events.empty()  # nothing more than one event per estimate
    reader.close()
    pub.undeclare()


def test_with_sample_adds_the_sample_of_each_estimate(server, http):
    sid = "ev-with-sample"
    http.post("/sessions", json={"backend": "ekf", "session_id": sid})
    reader = SSEReader(events_url(server, sid, "?with_sample=1"))
    data = experiments(1, 5, seed=32)
    est = http.post(f"/sessions/{sid}/samples",
                    json={"samples": [sample(data, k) for k in range(5)]}).json()["estimates"]
    got = reader.take(5)
    ref = EKF(None, engine="filterpy")  # x_std is one standard deviation: sqrt(diag P[k|k])
    for k, e in enumerate(got):
        assert e.data["u"] == data["u"][0, k].tolist() and e.data["y"] == data["y"][0, k].tolist()
        assert e.data["x_hat"] == est[k]["x_hat"] and e.data["session_id"] == sid
        ref.step(data["u"][0, k], data["y"][0, k])
        np.testing.assert_allclose(e.data["x_std"], np.sqrt(np.diag(ref.P_post)), rtol=1e-9)
    reader.close()


def test_a_stalled_reader_loses_the_oldest_events_counted_and_blocks_no_one(server, http):
    # 40000 events (7 MB): more than the kernel's socket buffers hold for a stalled client
    # (about 3 MB on loopback here), in batches that fit a reader's queue.
    sid, batches, per_batch = "ev-stall", 40, QUEUE
    n = batches * per_batch
    http.post("/sessions", json={"backend": "ekf", "session_id": sid})
    m0 = http.get("/metrics").text
    stalled = SSEReader(events_url(server, sid), read=False, rcvbuf=4096)
    live = SSEReader(events_url(server, sid))
    rng = np.random.default_rng(33)
    for _ in range(batches):
        U = 191.713 + 20 * rng.choice([-1.0, 1.0], size=(per_batch, 2))
        body = {"samples": [{"u": u.tolist(), "y": [49.7]} for u in U]}
        assert http.post(f"/sessions/{sid}/samples", json=body).status_code == 200
    got = live.take(n, timeout=120.0, kind=None)  # any kind: a drop would show up here
    assert [e.event for e in got] == ["message"] * n
    assert [e.data["k"] for e in got] == list(range(n))
    dropped = metric(http.get("/metrics").text, "evap_events_dropped_total") - \
        metric(m0, "evap_events_dropped_total")
    assert dropped > 0  # the stalled reader's queue overflowed (and only its queue)
    # Reading again, the stalled reader gets what the sockets held, then its running drop
    # count, then the newest QUEUE events: the oldest were the ones dropped.
    stalled.resume()
    before = []
    while (e := stalled.take(1, kind=None)[0]).event != "dropped":
        before.append(e.data["k"])
    assert e.data["dropped"] == dropped
    tail = stalled.take(QUEUE)
    assert before == list(range(len(before)))
    assert [e.data["k"] for e in tail] == list(range(n - QUEUE, n))
    assert len(before) + dropped + QUEUE == n
    stalled.close()
    live.close()


def test_readers_are_forgotten_on_disconnect_and_bounded(server, http):
    http.post("/sessions", json={"backend": "ekf", "session_id": "ev-many"})
    base = readers(http)
    open_ = [SSEReader(events_url(server, "ev-many")) for _ in range(MAX_READERS - int(base))]
    assert readers(http) == MAX_READERS
    refused = SSEReader(events_url(server, "ev-many"))
    assert refused.status == 503 and json.loads(refused.body)["error"] == "too_many_readers"
    for r in open_:
        r.close()
    wait_for(lambda: readers(http) == base, timeout=10.0, what="the readers to be forgotten")


def test_stream_ends_when_the_session_is_deleted(server, http):
    sid = "ev-deleted"
    http.post("/sessions", json={"backend": "ekf", "session_id": sid})
    base = readers(http)
    reader = SSEReader(events_url(server, sid))
    http.post(f"/sessions/{sid}/samples", json={"u": [191.7, 215.9], "y": [49.7]})
    assert reader.take(1)[0].data["k"] == 0
    http.delete(f"/sessions/{sid}")
    closed = reader.take(1, kind="closed")[0]
    assert closed.data == {"session_id": sid, "reason": "deleted"}
    assert reader.ended.wait(10.0)  # the server ended the stream
    wait_for(lambda: readers(http) == base, timeout=10.0, what="the reader to be forgotten")
    # A new session under the same id gets a fresh stream, nothing of the old one.
    http.post("/sessions", json={"backend": "ekf", "session_id": sid})
    again = SSEReader(events_url(server, sid))
    http.post(f"/sessions/{sid}/samples", json={"u": [191.7, 215.9], "y": [49.7]})
    assert again.take(1)[0].data["k"] == 0
    again.close()


def test_streams_end_at_once_when_the_service_stops(tmp_path):
    server = start_server(tmp_path, EVAP_ZENOH="off")
    try:
        httpx.post(f"{server.url}/sessions", json={"backend": "ekf", "session_id": "ev-stop"})
        reader = SSEReader(events_url(server, "ev-stop"))
        t0 = time.monotonic()
        assert server.stop() == 0
        # Not the server's 5 s graceful-shutdown timeout cancelling the stream: it was ended.
        assert time.monotonic() - t0 < 5.0
        closed = reader.take(1, kind="closed")[0]
        assert closed.data == {"session_id": "ev-stop", "reason": "closed: the service shut down"}
        assert "Traceback" not in server.log()
    finally:
        server.stop()
