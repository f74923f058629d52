"""Samples may carry their source time ``t``: a jump of more than 1.5 periods is a gap,
counted on the session and reported on the next estimate (``gap_periods``), over REST and
Zenoh, on a real uvicorn. Across a gap every backend steps as if the next sample were one
period later (the estimates equal those of the same samples sent without ``t``)."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from conftest import experiments, messages_on, metric, sample_publisher, zenoh_peer

N = 40
# 1 s periods (the evaporator's Ts); 1.4 periods is jitter, not a gap; 60 s is 59 missed
TIMES = [float(k) for k in range(30)] + [30.4] + [90.4 + k for k in range(N - 31)]


@pytest.fixture(scope="module")
def server(serve):
    return serve()


@pytest.fixture(scope="module")
def data():
    return experiments(1, N, seed=61)


def rows(data, with_t: bool) -> list[dict]:
    out = [{"u": data["u"][0, k].tolist(), "y": data["y"][0, k].tolist()} for k in range(N)]
    if with_t:
        for r, t in zip(out, TIMES, strict=True):
            r["t"] = t
    return out


def test_a_60_s_gap_over_rest_is_counted_and_reported(server, data):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        timed = c.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
        plain = c.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
        before = metric(c.get("/metrics").text, 'evap_sample_gaps_total{transport="http"}')
        got = [c.post(f"/sessions/{timed}/samples", json=r).json() for r in rows(data, True)]
        ref = c.post(f"/sessions/{plain}/samples",
                     json={"samples": rows(data, False)}).json()["estimates"]
        info = c.get(f"/sessions/{timed}").json()
        plain_info = c.get(f"/sessions/{plain}").json()
        after = metric(c.get("/metrics").text, 'evap_sample_gaps_total{transport="http"}')
    assert [e.get("gap_periods") for e in got] == [None] * 31 + [59] + [None] * (N - 32)
    assert info["gaps"] == {"count": 1, "periods_missed": 59, "t_last": TIMES[-1]}
    assert after - before == 1
    np.testing.assert_array_equal([e["x_hat"] for e in got], [e["x_hat"] for e in ref])
    assert "gaps" not in plain_info  # without t, as before


def test_a_time_that_does_not_increase_is_refused_and_changes_nothing(server, data):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        sid = c.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
        first = rows(data, True)[:3]
        c.post(f"/sessions/{sid}/samples", json={"samples": first})
        for t in (2.0, 1.5):
            r = c.post(f"/sessions/{sid}/samples", json={**rows(data, False)[3], "t": t})
            assert r.status_code == 422 and r.json()["error"] == "invalid_input"
            assert r.json()["detail"].startswith(f"t: {t} does not come after")
        batch = [{**rows(data, False)[3], "t": 5.0}, {**rows(data, False)[4], "t": 4.0}]
        r = c.post(f"/sessions/{sid}/samples", json={"samples": batch})
        assert r.status_code == 422 and "samples[1].t" in r.json()["detail"]
        info = c.get(f"/sessions/{sid}").json()
    assert info["k"] == 2 and info["gaps"]["t_last"] == 2.0  # nothing of the refused ones
    ok = httpx.post(f"{server.url}/sessions/{sid}/samples",
                    json={**rows(data, False)[3], "t": 3.0}).json()
    assert ok["k"] == 3 and "gap_periods" not in ok


def test_a_gap_over_zenoh_is_reported_on_the_estimate(server, data):
    sid = "timed-zenoh"
    with zenoh_peer(server) as (session, inbox):
        pub = sample_publisher(session, f"evap/{sid}/samples")
        for r in rows(data, True):
            pub.put(json.dumps({**r, "backend": "ekf"}))
        got = messages_on(inbox, f"evap/{sid}/x_hat", N)
    assert [m["k"] for m in got] == list(range(N))
    assert [m.get("gap_periods") for m in got] == [None] * 31 + [59] + [None] * (N - 32)
    text = httpx.get(server.url + "/metrics").text
    assert metric(text, 'evap_sample_gaps_total{transport="zenoh"}') == 1
