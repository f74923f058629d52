"""``GET /sessions/<id>/events`` on any replica (SPEC 9, service/cluster/streams.py): a real
``python -m service.router``, a real ``redis-server``, three uvicorn replicas with access keys,
SSE clients on plain sockets (tests/sse_client.py), all on 127.0.0.1.

- a stream read at a replica that does not own the session carries every estimate, in order,
  each event equal to the one a client of the owner gets directly (``?with_sample=1`` too,
  with the ``u`` and ``y`` that were posted), whichever transport brought the samples;
- refusals through the relay are the owner's (404 unknown or another tenant's session, 401
  without a key), and the relay's own limit of open streams answers 503 too_many_readers;
- a client that leaves the relay leaves no reader behind, at the owner or at the relay;
- a stalled client of the relay loses the oldest events, counted and told, and holds up no
  one (a client beside it gets every event);
- the owner SIGKILLed or SIGTERMed mid-stream: the relay's client gets ``event: closed`` within
  the lease and a few seconds, the stream ends, and a new stream (at any replica) works once
  the session has moved;
- the relay SIGKILLed mid-stream: the owner forgets the reader it ran for it;
- ``GET /sessions`` (forwarded too, to every replica) lists the caller's sessions cluster-wide.
"""

from __future__ import annotations

import json
import signal
import socket
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh
from conftest import experiments, free_port, metric, sample_publisher, wait_for
from sse_client import SSEReader
from test_cluster_replicas import Cluster, settled, start_router
from test_state_redis import REDIS, RedisServer

from service.access.keyfile import Role, add_key
from service.cluster.ownership import owner
from service.zenoh.config import client_config

pytestmark = pytest.mark.skipif(not Path(REDIS).exists(),
                                reason="needs Debian's redis-server (.ci/run installs it)")

IDS = ("r1", "r2", "r3")
MAX_READERS = 6  # EVAP_MAX_EVENT_READERS of every replica
QUEUE = 1000  # EVAP_EVENTS_QUEUE of every replica: one batch of samples
LEASE_S = 10.0  # Zenoh's default lease: a replica that vanished is gone from the views by then


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> dict:
    path = tmp_path_factory.mktemp("keys") / "keys.txt"
    path.write_text("# the test's keys\n")
    return {"path": path, "acme": add_key(path, "acme", Role.writer),
            "bob": add_key(path, "bob", Role.writer)}


@pytest.fixture(scope="module")
def replicas(tmp_path_factory, keys):
    """The cluster and its three replicas r1..r3, agreed; ``extra``: their settings."""
    tmp = tmp_path_factory.mktemp("events")
    redis = RedisServer(free_port(), tmp).start()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cluster, servers = None, {}
    extra = {"EVAP_API_KEYS": str(keys["path"]), "EVAP_METRICS_PUBLIC": "1",
             "EVAP_MAX_EVENT_READERS": str(MAX_READERS), "EVAP_EVENTS_QUEUE": str(QUEUE)}
    try:
        cluster = Cluster(tmp, endpoint, redis, start_router(tmp, endpoint))
        with ThreadPoolExecutor(3) as pool:  # started together: the start is most of the time
            started = {rid: pool.submit(cluster.replica, rid, 0, **extra) for rid in IDS}
            for rid, fut in started.items():
                servers[rid] = fut.result()
        wait_for(lambda: settled(servers.values(), set(IDS)), 60, "three replicas to agree")
        cluster.extra = extra
        yield cluster, servers
    finally:
        for srv in servers.values():
            srv.stop()
        if cluster is not None:
            cluster.router.terminate()
            cluster.router.wait(10)
        redis.stop()


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture(scope="module")
def acme(keys):
    with httpx.Client(timeout=30.0, headers=bearer(keys["acme"])) as c:
        yield c


def name_owned_by(rid: str, members, prefix: str) -> str:
    """A session name whose id in tenant acme the view ``members`` gives to ``rid``."""
    return next(f"{prefix}-{i}" for i in range(10_000)
                if owner(f"acme.{prefix}-{i}", set(members)) == rid)


def create(acme: httpx.Client, srv, name: str) -> str:
    r = acme.post(srv.url + "/sessions", json={"session_id": name, "backend": "ekf"})
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def events(srv, sid: str, key: str | None, query: str = "", **kw) -> SSEReader:
    return SSEReader(f"{srv.url}/sessions/{sid}/events{query}",
                     headers=bearer(key) if key else None, **kw)


def readers(srv) -> float:
    return metric(httpx.get(srv.url + "/metrics", timeout=10).text, "evap_event_readers")


def post(acme: httpx.Client, srv, sid: str, data: dict, ks: range) -> None:
    for k in ks:
        r = acme.post(f"{srv.url}/sessions/{sid}/samples",
                      json={"u": data["u"][0, k].tolist(), "y": data["y"][0, k].tolist()})
        assert r.status_code == 200 and r.json()["k"] == k, r.text


def test_a_stream_at_another_replica_is_the_owners_stream(replicas, keys, acme):
    cluster, servers = replicas
    r1, r2, r3 = (servers[rid] for rid in IDS)
    sid = create(acme, r2, name_owned_by("r1", IDS, "ev-same"))
    direct = events(r1, sid, keys["acme"])
    direct_with = events(r1, sid, keys["acme"], "?with_sample=1")
    relayed = events(r2, sid, keys["acme"])  # relayed from r1
    relayed_with = events(r3, sid, keys["acme"], "?with_sample=1")
    streams = [direct, direct_with, relayed, relayed_with]
    assert [s.status for s in streams] == [200] * 4
    assert relayed.headers["content-type"] == direct.headers["content-type"]
    data = experiments(1, 30, seed=411)
    got = {id(s): [] for s in streams}

    def collect(n: int) -> None:
        for s in streams:
            got[id(s)] += s.take(n, timeout=30.0, kind=None)

    post(acme, r2, sid, data, range(10))  # HTTP, forwarded to r1
    collect(10)
    with zenoh.open(client_config([cluster.endpoint])) as plant:
        pub = sample_publisher(plant, f"evap/{sid}/samples")  # blocking, as plants publish
        wait_for(lambda: pub.matching_status.matching, 30, "the replicas' subscribers")
        for k in range(10, 20):
            pub.put(json.dumps({"u": data["u"][0, k].tolist(), "y": data["y"][0, k].tolist()}))
        collect(10)
    post(acme, r1, sid, data, range(20, 30))  # HTTP, at the owner
    collect(10)
    plain, with_sample = got[id(direct)], got[id(direct_with)]
    assert [(e.event, e.id, e.data["k"]) for e in plain] == \
        [("message", str(k), k) for k in range(30)]
    assert got[id(relayed)] == plain  # event for event: the same kind, id and JSON
    assert got[id(relayed_with)] == with_sample
    for k, e in enumerate(with_sample):
        assert e.data["u"] == data["u"][0, k].tolist() and e.data["y"] == data["y"][0, k].tolist()
        assert {x: v for x, v in e.data.items() if x not in ("u", "y")} == plain[k].data
    for s in streams:
        s.close()


def test_refusals_through_the_relay_are_the_owners(replicas, keys, acme):
    _, servers = replicas
    sid = create(acme, servers["r1"], name_owned_by("r1", IDS, "ev-theirs"))
    unknown = f"acme.{name_owned_by('r1', IDS, 'ev-nobody')}"
    cases = [(unknown, keys["acme"], 404, "unknown_session"),  # r1 answers, r2 and r3 relay
             (sid, keys["bob"], 404, "unknown_session"),  # another tenant's session
             (sid, None, 401, "unauthorized")]
    for path_sid, key, status, kind in cases:
        answers = []
        for rid in IDS:
            r = events(servers[rid], path_sid, key)
            answers.append((r.status, json.loads(r.body)))
            r.close()
        assert answers[0][0] == status and answers[0][1]["error"] == kind, answers[0]
        assert answers[1] == answers[0] and answers[2] == answers[0], answers


def test_an_oversized_body_at_another_replica_is_refused_there(replicas, keys, acme):
    # The body limit stands in front of forwarding: a non-owner refuses it at once (413, the
    # limit named), forwards nothing, and the session at its owner is unchanged.
    cluster, servers = replicas
    sid = create(acme, servers["r1"], name_owned_by("r1", IDS, "big"))
    relay = servers["r2"]
    before = metric(httpx.get(relay.url + "/metrics", timeout=10).text,
                    "evap_cluster_forwarded_total")
    host, port = relay.url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10.0) as s:
        s.sendall((f"POST /sessions/{sid}/samples HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                   f"Authorization: Bearer {keys['acme']}\r\n"
                   "Content-Type: application/json\r\nContent-Length: 41000000\r\n\r\n")
                  .encode())
        answer = b""
        while b"}" not in answer:
            chunk = s.recv(65536)
            assert chunk, answer
            answer += chunk
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.split()[1] == b"413" and b"connection: close" in head.lower()
    err = json.loads(body)
    assert err["error"] == "body_too_large" and str(1 << 20) in err["detail"]
    assert metric(httpx.get(relay.url + "/metrics", timeout=10).text,
                  "evap_cluster_forwarded_total") == before
    assert acme.get(f"{servers['r1'].url}/sessions/{sid}").json()["k"] == -1


def test_a_client_that_leaves_the_relay_leaves_no_reader_and_the_limit_holds(replicas, keys,
                                                                              acme):
    _, servers = replicas
    r1, r2 = servers["r1"], servers["r2"]
    sid = create(acme, r1, name_owned_by("r1", IDS, "ev-leave"))
    base1, base2 = readers(r1), readers(r2)
    n = MAX_READERS - int(max(base1, base2))
    assert n >= 2
    opened = [events(r2, sid, keys["acme"], read=(i != 0), rcvbuf=4096) for i in range(n)]
    assert [s.status for s in opened] == [200] * n  # the first one never reads (stalled)
    wait_for(lambda: readers(r1) == base1 + n and readers(r2) == base2 + n, 30,
             "the relayed streams counted at the owner and at the relay")
    refused = events(r2, sid, keys["acme"])  # beyond r2's limit: r2 refuses, r1 is not asked
    assert refused.status == 503 and json.loads(refused.body)["error"] == "too_many_readers"
    refused.close()
    post(acme, r2, sid, experiments(1, 5, seed=412), range(5))
    opened[1].take(5, timeout=30.0)
    for s in opened:
        s.close()
    wait_for(lambda: readers(r1) == base1 and readers(r2) == base2, 30,
             "every reader forgotten, at the owner and at the relay")


def test_a_stalled_client_of_the_relay_loses_the_oldest_events_counted(replicas, keys, acme):
    """The relay's queue is bounded as a hub reader's: a client that does not read loses the
    oldest events (told in event: dropped, counted), and a client beside it loses none."""
    # 40 000 events (7 MB): more than the kernel's socket buffers hold for a stalled client
    # (about 3 MB on loopback), each batch read by the live client before the next is posted.
    _, servers = replicas
    r1, r2 = servers["r1"], servers["r2"]
    sid = create(acme, r1, name_owned_by("r1", IDS, "ev-stall"))
    batches, n = 40, 40 * QUEUE
    m0 = {r: httpx.get(servers[r].url + "/metrics").text for r in ("r1", "r2")}
    stalled = events(r2, sid, keys["acme"], read=False, rcvbuf=4096)
    live = events(r2, sid, keys["acme"])
    rng = np.random.default_rng(414)
    got = []
    for _ in range(batches):
        U = 191.713 + 20 * rng.choice([-1.0, 1.0], size=(QUEUE, 2))
        r = acme.post(f"{r1.url}/sessions/{sid}/samples",
                      json={"samples": [{"u": u.tolist(), "y": [49.7]} for u in U]})
        assert r.status_code == 200, r.text
        got += live.take(QUEUE, timeout=60.0, kind=None)  # any kind: a drop shows up here
    assert [(e.event, e.data["k"]) for e in got] == [("message", k) for k in range(n)]
    stalled.resume()
    seen = []
    while not seen or seen[-1].data.get("k") != n - 1:
        seen += stalled.take(1, timeout=60.0, kind=None)
    ks = [e.data["k"] for e in seen if e.event == "message"]
    totals = [e.data["dropped"] for e in seen if e.event == "dropped"]
    first = next(i for i, e in enumerate(seen) if e.event == "dropped")
    assert ks[:first] == list(range(first))  # what the sockets held: the oldest, in order
    assert ks == sorted(ks) and totals == sorted(totals) and totals[-1] > 0
    assert len(ks) + totals[-1] == n  # every event either came or was counted as dropped
    dropped = sum(metric(httpx.get(servers[r].url + "/metrics").text,
                         "evap_events_dropped_total") - metric(m0[r], "evap_events_dropped_total")
                  for r in ("r1", "r2"))
    assert dropped == totals[-1]  # at the relay, and at the owner if its reader overflowed
    print(f"stalled client of the relay: {first} events from the sockets, then {len(ks) - first} "
          f"more, {totals[-1]} dropped (reported {len(totals)} times)")
    stalled.close()
    live.close()


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["sigkill", "sigterm"])
def test_the_owner_going_away_closes_the_relayed_stream(replicas, keys, acme, sig):
    cluster, servers = replicas
    rid = f"rv{int(sig)}"
    victim = cluster.replica(rid, 0, **cluster.extra)
    members = {*IDS, rid}
    everyone = [*servers.values(), victim]
    try:
        wait_for(lambda: settled(everyone, members), 60, "four replicas to agree")
        r2 = servers["r2"]
        base2 = readers(r2)
        sid = create(acme, r2, name_owned_by(rid, members, f"ev-{rid}"))
        stream = events(r2, sid, keys["acme"])
        assert stream.status == 200
        post(acme, r2, sid, experiments(1, 3, seed=413), range(3))
        assert [e.data["k"] for e in stream.take(3, timeout=30.0)] == [0, 1, 2]
        # In the store, so that the session outlives a SIGKILL (HTTP samples have no ring)
        store = cluster.redis.client()
        k = acme.get(f"{r2.url}/sessions/{sid}").json()["k"]
        wait_for(lambda: store.hget(f"evap:sess:{sid}", "k") == str(k).encode(), 30,
                 "the session's snapshot")
        store.close()
        t0 = time.monotonic()
        victim.proc.send_signal(sig)
        closed = stream.take(1, timeout=LEASE_S + 5.0, kind="closed")[0]
        after = time.monotonic() - t0
        assert closed.data["session_id"] == sid and closed.data["reason"], closed
        print(f"{sig.name}: event: closed at the relay {after:.2f} s after the signal "
              f"({closed.data['reason']!r})")
        assert stream.ended.wait(5.0), "the relayed stream did not end after event: closed"
        victim.proc.wait(30)
    finally:
        victim.stop()
    wait_for(lambda: readers(r2) == base2, 30, "the relay to forget its stream")
    wait_for(lambda: settled(servers.values(), set(IDS)), 60, "the three replicas to agree")

    last = []

    def reconnects() -> bool:  # the session moved: a new stream works, at any replica
        s = events(servers["r3"], sid, keys["acme"])
        s.close()
        last[:] = [s.status, s.body]
        return s.status == 200

    try:
        wait_for(reconnects, 30, "a new stream of the moved session")
    except TimeoutError as exc:
        raise AssertionError(f"{exc}: last answer {last}") from None
    for srv in servers.values():
        assert "Traceback" not in srv.log(), srv.log()[-3000:]
    np.testing.assert_equal(readers(r2), base2)


def test_a_relay_that_dies_leaves_no_reader_at_the_owner(replicas, keys, acme):
    """The relay SIGKILLed mid-stream: its stream key's liveliness token lapses with its Zenoh
    session, and the owner forgets the reader it ran for it (no reader leaks)."""
    cluster, servers = replicas
    relay = cluster.replica("rx", 0, **cluster.extra)
    members = {*IDS, "rx"}
    try:
        wait_for(lambda: settled([*servers.values(), relay], members), 60,
                 "four replicas to agree")
        r1 = servers["r1"]
        sid = create(acme, r1, name_owned_by("r1", members, "ev-relay-dies"))
        base = readers(r1)
        stream = events(relay, sid, keys["acme"])
        assert stream.status == 200
        wait_for(lambda: readers(r1) == base + 1, 30, "the owner's reader for the relay")
        post(acme, r1, sid, experiments(1, 2, seed=415), range(2))
        assert [e.data["k"] for e in stream.take(2, timeout=30.0)] == [0, 1]
        relay.proc.send_signal(signal.SIGKILL)
        relay.proc.wait(30)
        wait_for(lambda: readers(r1) == base, LEASE_S + 10.0,
                 "the owner to forget the dead relay's reader")
        stream.close()
    finally:
        relay.stop()
    wait_for(lambda: settled(servers.values(), set(IDS)), 60, "the three replicas to agree")
    for srv in servers.values():
        assert "Traceback" not in srv.log(), srv.log()[-3000:]


def test_the_session_list_is_the_clusters_at_every_replica(replicas, keys, acme):
    """``GET /sessions`` at any replica: the caller's sessions on all three, sorted (each
    replica holds only those it owns); another tenant's list has none of them."""
    _, servers = replicas
    made = {create(acme, servers["r1"], name_owned_by(rid, IDS, f"ev-list-{rid}"))
            for rid in IDS}
    with httpx.Client(timeout=30.0, headers=bearer(keys["bob"])) as bob:
        theirs = create(bob, servers["r2"], "ev-list-bob")
        lists = []
        for srv in servers.values():
            listed = acme.get(srv.url + "/sessions").json()["sessions"]
            lists.append(listed)
            assert made <= set(listed) and listed == sorted(listed), listed
            assert all(s.startswith("acme.") for s in listed), listed
            assert bob.get(srv.url + "/sessions").json()["sessions"] == [theirs]
            r = httpx.get(srv.url + "/sessions", timeout=10)
            assert r.status_code == 401 and r.json()["error"] == "unauthorized", r.text
        assert lists[0] == lists[1] == lists[2]
        # each replica's own part: the forwarded form of the request, as replicas ask it
        own = {rid: set(acme.get(srv.url + "/sessions",
                                 headers={"x-evap-forwarded": "test"}).json()["sessions"])
               for rid, srv in servers.items()}
        for rid in IDS:
            assert {s for s in made if owner(s, set(IDS)) == rid} <= own[rid]
        assert not (own["r1"] & own["r2"]) and not (own["r2"] & own["r3"])
        bob.delete(f"{servers['r3'].url}/sessions/{theirs}")
    for sid in made:
        assert acme.delete(f"{servers['r2'].url}/sessions/{sid}").status_code == 204
