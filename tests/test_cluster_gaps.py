"""Replicas behind a router that is SIGKILLed twice in 30 s while plain Zenoh publishers
stream timestamped samples: no sample is lost unreported. Every sample a publisher put while
no replica could receive it shows, on the session's next estimate, as ``gap_periods`` (the
session's ``gaps.periods_missed`` adds them up), so that applied + missed = published for every
session. Real processes: redis-server, ``python -m service.router``, two uvicorn replicas, a
plant that is a Zenoh client of the router (reconnecting by itself)."""

from __future__ import annotations

import contextlib
import json
import threading
import time

import httpx
import pytest
import zenoh
from conftest import experiments, free_port, sample_publisher, wait_for
from test_cluster_replicas import Cluster, settled, start_router, stop_all
from test_state_redis import RedisServer

from service.zenoh.config import client_config

SIDS = [f"gap-{i:02d}" for i in range(12)]
ROUNDS = 500  # one sample of every session per round; t advances one period (1 s) a round
RATE_HZ = 12.0


@pytest.fixture
def cluster(tmp_path):
    redis = RedisServer(free_port(), tmp_path).start()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    c = Cluster(tmp_path, endpoint, redis, start_router(tmp_path, endpoint))
    try:
        yield c
    finally:
        c.router.kill()
        c.router.wait(10)
        redis.stop()


def test_router_kills_leave_no_sample_lost_unreported(cluster):
    servers = {rid: cluster.replica(rid, 3) for rid in ("r1", "r2")}
    wait_for(lambda: settled(servers.values(), set(servers)), 90, "two replicas to agree")
    data = experiments(len(SIDS), ROUNDS, seed=331)
    url = servers["r1"].url

    def final() -> dict:
        return {s: httpx.get(f"{url}/sessions/{s}", timeout=10).json() for s in SIDS}

    session = zenoh.open(client_config([cluster.endpoint], retry_s=(0.2, 1.0)))
    published = 0
    done = threading.Event()
    try:
        pubs = {s: sample_publisher(session, f"evap/{s}/samples") for s in SIDS}
        wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 30,
                 "the replicas' subscribers")

        def plant() -> None:  # a plain publisher: puts on, whether anybody listens or not
            nonlocal published
            t0 = time.monotonic()
            for k in range(ROUNDS):
                for i, sid in enumerate(SIDS):
                    msg = {"u": data["u"][i, k].tolist(), "y": data["y"][i, k].tolist(),
                           "t": float(k)}
                    if k == 0:
                        msg["backend"] = "ekf"
                    pubs[sid].put(json.dumps(msg))
                published = k + 1
                time.sleep(max(0.0, t0 + (k + 1) / RATE_HZ - time.monotonic()))
            done.set()

        thread = threading.Thread(target=plant, daemon=True)
        thread.start()
        for _ in range(2):  # two SIGKILLs of the router within 30 s, each down for 2 s
            time.sleep(5)
            cluster.router.kill()
            cluster.router.wait(10)
            time.sleep(2)
            cluster.restart_router()
        assert done.wait(ROUNDS / RATE_HZ + 60), "the plant did not finish"
        wait_for(lambda: settled(servers.values(), set(servers)), 90, "the view again")
        # every session has applied its last published sample (the owner may still restore)
        wait_for(lambda: all(i.get("gaps", {}).get("t_last") == ROUNDS - 1
                             and i.get("pending") == 0 for i in final().values()), 90,
                 "the last samples to be applied")
    finally:
        done.set()
        session.close()
        infos = {}
        with contextlib.suppress(Exception):  # a failure above says what went wrong
            infos = final()
        stop_all(servers)
    lost = {s: ROUNDS - (i["k"] + 1) for s, i in infos.items()}
    missed = {s: i["gaps"]["periods_missed"] for s, i in infos.items()}
    assert published == ROUNDS
    assert missed == lost, (missed, lost)  # every lost sample reported as a gap
    assert sum(lost.values()) > 0  # the kills did cost samples: the check had work to do
