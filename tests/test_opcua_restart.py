"""Restarts mid-run, with the bridge a real process: the plant's OPC UA server (stopped and
started again on its port) and the service (stopped by SIGINT, or killed by SIGKILL, and
started again on its port). No tick the bounded buffer could hold is lost, none is sent
twice, and the estimates are still those of posting the same samples straight to a session.
"""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest
from conftest import free_port, wait_for
from opcua_helpers import (
    CuttingProxy,
    ThreadedPlant,
    bridge_table,
    drive,
    plant_table,
    post_direct,
    quiesce,
    reconstruct,
    session_k,
    start_bridge,
    start_service,
)

HOLD_S = 0.5  # how long the plant holds each sample while something is away (2.5 ticks)


@pytest.fixture
def plant():
    p = ThreadedPlant(n=1, port=free_port(), inputs=("steps",), seed=11)
    p.start()
    p.advance()
    yield p
    p.close()


def _start(tmp_path, plant, service_url):
    path = tmp_path / "map.toml"
    path.write_text(bridge_table(plant.srv.url, service_url, extra="buffer = 1000")
                    + plant_table(plant, 0, "restart-0", "ekf"))
    return start_bridge(path, tmp_path / "bridge.log")


def _segments(ks: list[int]) -> list[list[int]]:
    """The written k split where a session started again at 0."""
    out: list[list[int]] = []
    for k in ks:
        if k == 0 or not out:
            out.append([])
        out[-1].append(k)
    return out


def test_a_plant_server_restart_loses_no_tick_and_sends_none_twice(tmp_path, serve, plant):
    svc = serve(EVAP_ZENOH="off")
    bridge = _start(tmp_path, plant, svc.url)
    try:
        drive(plant, 5)
        plant.stop()
        time.sleep(1.5)  # not a synchronisation: the server stays away this long
        plant.start()  # the same port and plants: the simulation goes on
        drive(plant, 5)
        quiesce(plant)
    finally:
        assert bridge.stop() == 0, bridge.log()
    assert "connection lost" in bridge.log()
    writes = plant.estimates(0)
    ks = [w["k"] for w in writes]
    assert ks == list(range(len(ks)))  # one session, kept; every estimate written once
    U, Y = reconstruct(plant, 0, writes)
    ref = post_direct(svc.url, "ekf", U, Y, session="direct-plant-restart")
    np.testing.assert_array_equal([[w["X2_hat"], w["P2_hat"]] for w in writes],
                                  [r["x_hat"] for r in ref])
    s = plant.status(0)
    assert s["samples"] == s["answered"] == len(writes) and s["dropped"] == 0
    assert s["gap_reasons"].get("plant_disconnected", 0) + s["gap_reasons"].get(
        "bad_quality", 0) >= 1  # the ticks while away were gaps, not samples
    assert session_k(svc.url, "restart-0") == ks[-1]


@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGKILL], ids=["sigint", "sigkill"])
def test_a_service_restart_loses_no_tick_and_sends_none_twice(tmp_path, plant, how):
    port = free_port()
    svc = start_service(port, tmp_path / "service.log")
    bridge = _start(tmp_path, plant, svc.url)
    away: list[float] = []
    try:
        drive(plant, 4)
        svc.proc.send_signal(how)
        svc.proc.wait(30)
        for _ in range(3):  # the plant goes on while the service is away
            plant.advance()
            away.append(plant.last_time())
            time.sleep(HOLD_S)  # not a synchronisation: the sample is held this long
        svc = start_service(port, tmp_path / "service.log")  # same URL, no sessions
        drive(plant, 3)
        quiesce(plant)
    finally:
        assert bridge.stop() == 0, bridge.log()
    try:
        _check_service_restart(plant, svc, away)
    finally:
        svc.stop()


def _check_service_restart(plant, svc, away: list[float], over_zenoh: bool = False) -> None:
    writes = plant.estimates(0)
    segments = _segments([w["k"] for w in writes])
    assert all(seg == list(range(len(seg))) for seg in segments)
    assert len(segments) == 2  # the service lost the session: created again, same id
    s = plant.status(0)
    # Lost nothing the buffer could hold, sent nothing twice: one estimate per sampled tick.
    assert s["dropped"] == 0 and s["unanswered"] == 0 and s["refused"] == 0
    assert s["samples"] == s["answered"] == len(writes)
    # Over REST the bridge creates the session again; over Zenoh its next sample does.
    assert (s["session_recreated"] >= 1) != over_zenoh
    # In order: the ticks buffered while the service was away were sent late, in order,
    # each of the plant's samples of that time among them.
    times = [w["source_time"] for w in writes]
    assert times == sorted(times)
    for t in away:
        assert any(abs(x - t) < 5e-4 for x in times), "a sample of the outage is missing"
    new = writes[-len(segments[-1]):]
    assert session_k(svc.url, "restart-0") == new[-1]["k"]
    U, Y = reconstruct(plant, 0, new)
    ref = post_direct(svc.url, "ekf", U, Y, session=f"direct-restart-{over_zenoh}")
    np.testing.assert_array_equal([[w["X2_hat"], w["P2_hat"]] for w in new],
                                  [r["x_hat"] for r in ref])


def test_over_zenoh_a_service_restart_loses_no_tick_and_sends_none_twice(tmp_path, plant):
    """The map's service a Zenoh endpoint; the service stopped (SIGINT) and started again on
    that endpoint without its sessions. While it is away no sample can be published (no
    subscriber matches): the ticks wait in the outbox and go, in order, once it is back."""
    port, zport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    env = {"EVAP_ZENOH": "on", "EVAP_ZENOH_LISTEN": endpoint}
    svc = start_service(port, tmp_path / "service.log", **env)
    bridge = _start(tmp_path, plant, endpoint)
    away: list[float] = []
    try:
        drive(plant, 4)
        svc.proc.send_signal(signal.SIGINT)
        svc.proc.wait(30)
        for _ in range(3):
            plant.advance()
            away.append(plant.last_time())
            time.sleep(HOLD_S)  # not a synchronisation: the sample is held this long
        svc = start_service(port, tmp_path / "service.log", **env)
        drive(plant, 3)
        quiesce(plant)
    finally:
        assert bridge.stop() == 0, bridge.log()
    try:
        _check_service_restart(plant, svc, away, over_zenoh=True)
    finally:
        svc.stop()


def test_a_lost_answer_is_not_sent_again(tmp_path, serve, plant):
    """The connection breaks after the service applied a sample and before its answer
    arrived: the bridge reads the session back, sends nothing twice, and writes the estimate
    the session still holds."""
    svc = serve(EVAP_ZENOH="off")
    proxy = CuttingProxy(int(svc.url.rsplit(":", 1)[1]))
    bridge = _start(tmp_path, plant, proxy.url)
    try:
        drive(plant, 3)
        for _ in range(3):
            proxy.cut()
            wait_for(lambda: proxy.cuts and not proxy._armed.is_set(), 30, "a cut answer")
            drive(plant, 2)
        quiesce(plant)
    finally:
        assert bridge.stop() == 0, bridge.log()
        proxy.close()
    assert proxy.cuts == 3
    assert bridge.log().count("applied without an answer reaching the bridge") == 3
    writes = plant.estimates(0)
    ks = [w["k"] for w in writes]
    assert ks == list(range(len(ks)))  # nothing twice, and every estimate written
    s = plant.status(0)
    assert s["samples"] == s["answered"] == len(writes) == session_k(svc.url, "restart-0") + 1
    U, Y = reconstruct(plant, 0, writes)
    ref = post_direct(svc.url, "ekf", U, Y, session="direct-lost-answer")
    np.testing.assert_array_equal([[w["X2_hat"], w["P2_hat"]] for w in writes],
                                  [r["x_hat"] for r in ref])
