"""Limits: idle eviction, the maximum number of sessions, the per-session backlog."""

from __future__ import annotations

import httpx
from conftest import wait_for

SAMPLE = {"u": [191.713, 215.888], "y": [49.743]}
HUGE_U = {"u": [1e300, 1e300], "y": [49.0]}  # finite input, the EKF's prediction overflows


def test_idle_sessions_are_evicted(serve):
    server = serve(EVAP_ZENOH="off", EVAP_IDLE_TIMEOUT_S="0.5")
    with httpx.Client(base_url=server.url, timeout=10.0) as http:
        sid = http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
        assert http.post(f"/sessions/{sid}/samples", json=SAMPLE).json()["k"] == 0
        # GET does not count as activity, so polling it does not keep the session alive.
        wait_for(lambda: http.get(f"/sessions/{sid}").status_code == 404, timeout=20.0,
                 what="idle eviction")
        r = http.post(f"/sessions/{sid}/samples", json=SAMPLE)
        assert r.status_code == 404 and r.json()["error"] == "unknown_session"
        assert "evap_sessions_evicted_total 1.0" in http.get("/metrics").text


def test_max_sessions_refuses_then_frees(serve):
    server = serve(EVAP_ZENOH="off", EVAP_MAX_SESSIONS="3")
    with httpx.Client(base_url=server.url, timeout=10.0) as http:
        ids = [http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
               for _ in range(3)]
        r = http.post("/sessions", json={"backend": "ekf_augmented"})
        assert r.status_code == 503 and r.json()["error"] == "too_many_sessions"
        assert "3" in r.json()["detail"]
        assert sorted(http.get("/sessions").json()["sessions"]) == sorted(ids)
        assert http.delete(f"/sessions/{ids[0]}").status_code == 204
        assert http.post("/sessions", json={"backend": "ekf_augmented"}).status_code == 201


def test_backlog_limit_per_session(serve):
    server = serve(EVAP_ZENOH="off", EVAP_MAX_PENDING="5")
    with httpx.Client(base_url=server.url, timeout=10.0) as http:
        sid = http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
        r = http.post(f"/sessions/{sid}/samples", json={"samples": [SAMPLE] * 6})
        assert r.status_code == 429 and r.json()["error"] == "backlog_full"
        assert http.get(f"/sessions/{sid}").json()["k"] == -1
        r = http.post(f"/sessions/{sid}/samples", json={"samples": [SAMPLE] * 5})
        assert [e["k"] for e in r.json()["estimates"]] == [0, 1, 2, 3, 4]
        # A batch that fails at its second sample: the samples after it are dropped, and
        # the whole backlog is free again (the queued-sample count follows every path).
        r = http.post(f"/sessions/{sid}/samples", json={"samples": [SAMPLE, HUGE_U] + [SAMPLE] * 3})
        assert r.status_code == 422 and r.json()["error"] == "non_finite_estimate"
        info = http.get(f"/sessions/{sid}").json()
        assert info["k"] == 5 and info["pending"] == 0
        r = http.post(f"/sessions/{sid}/samples", json={"samples": [SAMPLE] * 5})
        assert [e["k"] for e in r.json()["estimates"]] == [6, 7, 8, 9, 10]


def test_graceful_shutdown_exits_cleanly(serve):
    server = serve(EVAP_ZENOH="on")
    with httpx.Client(base_url=server.url, timeout=10.0) as http:
        sid = http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
        http.post(f"/sessions/{sid}/samples", json=SAMPLE)
    assert server.stop() == 0, server.log()
    assert "Traceback" not in server.log()
