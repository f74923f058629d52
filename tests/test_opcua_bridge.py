"""The OPC UA bridge end to end: a real asyncua plant server (driven clock), the bridge as a
real process, the real service on 127.0.0.1.

- The estimates written to the plant's nodes are those the service answers when the same
  samples are posted straight to it (EKF and the shipped meta-filter), with the sample's
  source timestamp, x_std as one standard deviation (what the service answers); F200 served in
  t/h and scaled by the map.
- Bad-quality and stale values make counted gaps (per plant, on the status and gaps nodes),
  and nothing is sent for them.
- A bridge stalled by SIGSTOP sends the ticks it missed late, each once.
- What an answer becomes: x_std one standard deviation, x_band95 1.96 of them, nothing
  written for an estimate of another class's length.
"""

from __future__ import annotations

import asyncio
import json
import signal
import time
from collections import deque

import httpx
import numpy as np
import pytest
from asyncua import ua
from conftest import free_port, wait_for
from opcua_helpers import (
    SHIPPED_MODEL,
    ThreadedPlant,
    bridge_table,
    drive,
    plant_table,
    post_direct,
    quiesce,
    reconstruct,
    session_k,
    start_bridge,
    wait_bridge_up,
)
from tolerances import float32_tolerance

from clients.opcua.bridge import HALF_WIDTH_95, PlantRunner
from clients.opcua.mapfile import parse
from clients.opcua.sampling import Sample
from clients.opcua.service_link import Answer, Pending, ServiceHealth

N_LAYER = 4  # the shipped model's blocks

T_PER_H = 60.0 / 1000.0  # the plant serves F200 in t/h: class value = value / T_PER_H


@pytest.fixture
def plant():
    p = ThreadedPlant(n=2, port=free_port(), inputs=("prbs", "steps"), seed=7,
                      f200_unit="t/h")
    p.start()
    p.advance()  # a first sample, so that every node has a value
    yield p
    p.close()


def _map(tmp_path, plant, service_url, backend, stale_s=60.0):
    text = bridge_table(plant.srv.url, service_url, stale_s=stale_s) + "".join(
        plant_table(plant, i, f"opcua-{backend}-{i}", backend, f200_scale=1 / T_PER_H)
        for i in range(2))
    path = tmp_path / "map.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("backend", ["ekf", "meta_filter"])
def test_estimates_equal_posting_the_same_samples(tmp_path, serve, plant, backend):
    env = {"EVAP_ZENOH": "off"}
    if backend == "meta_filter":
        env["EVAP_MODEL"] = str(SHIPPED_MODEL)
    svc = serve(**env)
    bridge = start_bridge(_map(tmp_path, plant, svc.url, backend), tmp_path / "bridge.log")
    try:
        drive(plant, 25, plants=(0, 1))
        quiesce(plant, (0, 1))
    finally:
        assert bridge.stop() == 0, bridge.log()
    for i in range(2):
        writes = plant.estimates(i)
        ks = [w["k"] for w in writes]
        assert ks == list(range(len(ks))), f"plant {i}: k written {ks}"
        assert len({w["source_time"] for w in writes}) >= 25  # each driven sample taken
        U, Y = reconstruct(plant, i, writes)
        # F200 went through t/h on the plant and the map's scale on the bridge: to the bit,
        # the class's value is that round trip (at the edge of the input support it matters).
        U[:, 1] = (1 / T_PER_H) * (U[:, 1] * T_PER_H) + 0.0
        ref = post_direct(svc.url, backend, U, Y, session=f"direct-{backend}-{i}")
        # The EKF to the bit; the meta-filter as float32 estimates of two code paths (the
        # bridge's two sessions are stepped in one batch, the reference alone).
        tol = {"rtol": 0.0, "atol": 0.0} if backend == "ekf" else float32_tolerance(N_LAYER)
        np.testing.assert_allclose([[w["X2_hat"], w["P2_hat"]] for w in writes],
                                   [r["x_hat"] for r in ref], **tol)
        np.testing.assert_allclose([[w["X2_std"], w["P2_std"]] for w in writes],
                                   [r["x_std"] for r in ref], **tol)
        if backend == "meta_filter":
            assert [w["in_support"] for w in writes] == [r["in_support"] for r in ref]
        status = json.loads(writes[-1]["status"])
        # No gap once sampling began (ticks before the first connection may be gaps).
        assert status["gaps"] == json.loads(writes[0]["status"])["gaps"]
        assert status["dropped"] == 0
        assert status["answered"] == ks[-1] + 1  # every answer was written
        assert session_k(svc.url, f"opcua-{backend}-{i}") == ks[-1]


def test_over_zenoh_the_estimates_equal_posting_the_same_samples(tmp_path, serve, plant):
    """The map's service a Zenoh endpoint: the bridge publishes on evap/<id>/samples (the
    service creates the sessions, EKF its default backend) and writes what comes back on
    evap/<id>/x_hat; the same samples posted over REST give the same estimates, to the bit."""
    svc = serve()  # Zenoh on, listening on its own loopback port
    bridge = start_bridge(_map(tmp_path, plant, svc.zenoh_endpoint, "ekf"),
                          tmp_path / "bridge.log")
    try:
        drive(plant, 25, plants=(0, 1))
        quiesce(plant, (0, 1))
    finally:
        assert bridge.stop() == 0, bridge.log()
    assert "as mapped" not in bridge.log()  # no warning: the backend is the mapped one
    for i in range(2):
        writes = plant.estimates(i)
        ks = [w["k"] for w in writes]
        assert ks == list(range(len(ks))) and len(ks) >= 25, f"plant {i}: k written {ks}"
        U, Y = reconstruct(plant, i, writes)
        U[:, 1] = (1 / T_PER_H) * (U[:, 1] * T_PER_H) + 0.0
        ref = post_direct(svc.url, "ekf", U, Y, session=f"direct-zenoh-{i}")
        np.testing.assert_array_equal([[w["X2_hat"], w["P2_hat"]] for w in writes],
                                      [r["x_hat"] for r in ref])
        np.testing.assert_array_equal([[w["X2_std"], w["P2_std"]] for w in writes],
                                      [r["x_std"] for r in ref])
        status = json.loads(writes[-1]["status"])
        assert (status["dropped"], status["unanswered"], status["refused"]) == (0, 0, 0)
        assert status["answered"] == ks[-1] + 1
        assert session_k(svc.url, f"opcua-ekf-{i}") == ks[-1]  # created by the samples


def test_bad_quality_and_stale_values_make_counted_gaps(tmp_path, serve, plant):
    svc = serve(EVAP_ZENOH="off")
    bridge = start_bridge(_map(tmp_path, plant, svc.url, "ekf", stale_s=1.0),
                          tmp_path / "bridge.log")
    try:
        wait_bridge_up(plant, (0, 1))  # (the first sample may be stale by then: gaps)
        drive(plant, 3, plants=(0, 1))
        plant.set_status(0, "P2", ua.StatusCodes.BadSensorFailure)  # plant 0's y only
        plant.advance()
        bad_t = plant.last_time()

        def gaps(i, reason):
            s = plant.status(i)
            return s["gap_reasons"].get(reason, 0) if s else 0

        wait_for(lambda: gaps(0, "bad_quality") >= 3, 30, "bad-quality gaps")
        plant.set_status(0, "P2", None)
        drive(plant, 2, plants=(0, 1))
        # Stale: the plant stops refreshing its values; stale_s = 1 s at period 0.2 s.
        stale0 = [gaps(i, "stale") for i in range(2)]
        wait_for(lambda: all(gaps(i, "stale") >= stale0[i] + 3 for i in range(2)), 30,
                 "stale gaps")
        drive(plant, 2, plants=(0, 1))
        plant1_bad = gaps(1, "bad_quality")  # before quiesce makes every plant's y Bad
        quiesce(plant, (0, 1))
    finally:
        assert bridge.stop() == 0, bridge.log()
    for i in range(2):
        s = plant.status(i)  # final: nothing was in flight
        assert s["ticks"] == s["samples"] + s["gaps"]
        assert s["gaps"] == sum(s["gap_reasons"].values())
        assert s["gaps"] == plant.writes(i)[-1]["gaps"]  # the gaps node agrees
        # Nothing was sent for a gap: the service has exactly the samples, all answered.
        ks = [w["k"] for w in plant.estimates(i)]
        assert ks == list(range(len(ks)))
        assert s["samples"] == s["answered"] == ks[-1] + 1 == session_k(svc.url,
                                                                      f"opcua-ekf-{i}") + 1
    assert plant1_bad == 0  # counted per plant
    assert not any(abs(w["source_time"] - bad_t) < 5e-4 for w in plant.estimates(0))
    assert any(abs(w["source_time"] - bad_t) < 5e-4 for w in plant.estimates(1))


def test_a_stalled_bridge_sends_missed_ticks_late_once(tmp_path, serve, plant):
    svc = serve(EVAP_ZENOH="off")
    bridge = start_bridge(_map(tmp_path, plant, svc.url, "ekf"), tmp_path / "bridge.log")
    try:
        drive(plant, 2, plants=(0, 1))
        before = plant.status(0)["ticks"]
        held = plant.last_time()
        bridge.proc.send_signal(signal.SIGSTOP)
        try:
            time.sleep(1.5)  # not a synchronisation: the stall itself (7 ticks at 0.2 s)
            plant.advance()  # the plant moves on while the bridge is stopped
        finally:
            bridge.proc.send_signal(signal.SIGCONT)
        drive(plant, 2, plants=(0, 1))
        quiesce(plant, (0, 1))
    finally:
        assert bridge.stop() == 0, bridge.log()
    s = plant.status(0)
    assert s["late"] >= 5, s
    assert s["ticks"] - before >= 7 + 2
    writes = plant.estimates(0)
    ks = [w["k"] for w in writes]
    assert ks == list(range(len(ks)))  # each tick once, in order
    # The missed ticks were taken with what the bridge knew at their time: the held sample,
    # not the one that arrived during the stall.
    assert sum(abs(w["source_time"] - held) < 5e-4 for w in writes) >= 7
    assert s["samples"] == s["answered"] == ks[-1] + 1 == session_k(svc.url, "opcua-ekf-0") + 1
    # Each sample carried its tick's time, not the time it was sent: the late ticks are no
    # gap at the service, and the last time is on the bridge's clock (whole multiples of
    # period_s in Unix time).
    gaps = httpx.get(f"{svc.url}/sessions/opcua-ekf-0", timeout=10.0).json()["gaps"]
    assert gaps["count"] == 0 == gaps["periods_missed"], gaps
    assert abs(gaps["t_last"] / 0.2 - round(gaps["t_last"] / 0.2)) < 1e-6
    assert time.time() - 60 < gaps["t_last"] < time.time()


def test_ticks_a_stalled_bridge_could_not_hold_are_a_gap_at_the_service(tmp_path, serve, plant):
    """With ``buffer = 2`` a stall of 3 s (15 ticks of 0.2 s) drops all but the newest ticks
    (counted ``dropped``); the next sample's time tells the service how long nothing came:
    one gap of round(dt / Ts) - 1 of the evaporator's periods (Ts = 1 s)."""
    svc = serve(EVAP_ZENOH="off")
    path = _map(tmp_path, plant, svc.url, "ekf")
    path.write_text(path.read_text().replace("period_s = 0.2", "period_s = 0.2\nbuffer = 2"))
    bridge = start_bridge(path, tmp_path / "bridge.log")
    try:
        drive(plant, 2, plants=(0, 1))
        bridge.proc.send_signal(signal.SIGSTOP)
        try:
            time.sleep(3.0)  # not a synchronisation: the stall itself
        finally:
            bridge.proc.send_signal(signal.SIGCONT)
        drive(plant, 2, plants=(0, 1))
        # As quiesce, with the ticks dropped from the full outbox among the samples.
        for i in range(2):
            plant.set_status(i, "P2", ua.StatusCodes.BadNoCommunication)
        plant.advance()

        def quiet(i):
            s = plant.status(i)
            return (s and s["state"] == "gap" and s["buffered"] == 0
                    and s["answered"] == s["written"] == len(plant.estimates(i))
                    == session_k(svc.url, f"opcua-ekf-{i}") + 1)

        wait_for(lambda: all(quiet(i) for i in range(2)), 60, "the bridge to go quiet")
    finally:
        assert bridge.stop() == 0, bridge.log()
    for i in range(2):
        s = plant.status(i)
        assert s["dropped"] >= 10 and s["unanswered"] == s["refused"] == 0, s
        dt = (s["dropped"] + 1) * 0.2  # from the last tick before the drop to the next one
        gaps = httpx.get(f"{svc.url}/sessions/opcua-ekf-{i}", timeout=10.0).json()["gaps"]
        assert gaps["count"] == 1, (gaps, s)
        assert gaps["periods_missed"] == round(dt / 1.0) - 1, (gaps, s)


def test_an_answer_is_written_as_one_standard_deviation_and_a_band(tmp_path):
    """No server needed: the runner's queue of writes is what goes to the plant's nodes."""
    nodes = lambda end: [f"ns=2;s=Q.h{j}{end}" for j in (1, 2, 3, 4)]  # noqa: E731
    cfg = parse({"bridge": {"server": "opc.tcp://127.0.0.1:4840"},
                 "plant": [{"session": "qt", "plant": "quadruple_tank",
                            "u": ["ns=2;s=Q.v1", "ns=2;s=Q.v2"],
                            "y": ["ns=2;s=Q.y1", "ns=2;s=Q.y2"], "x_hat": nodes("_hat"),
                            "x_std": nodes("_std"), "x_band95": nodes("_band95"),
                            "k": "ns=2;s=Q.k"}]}, tmp_path / "map.toml")
    runner = PlantRunner(cfg.plants[0], None, cfg, None, deque(), ServiceHealth())
    pending = Pending(0, 0.0, Sample((3.0, 3.0), (6.1, 6.4), 1000.0), 1000.0)
    x_hat, x_std = [12.0, 12.5, 1.6, 1.4], [0.08, 0.09, 0.2, 0.25]
    asyncio.run(runner.on_answers([Answer(pending, 0, x_hat, x_std, None),
                                   Answer(pending, 1, x_hat[:2], x_std[:2], None)]))
    assert len(runner._writes) == 1  # the estimate of 2 states (another class's) is not
    items, source_time, _ = runner._writes[0]
    assert source_time == 1000.0
    band = [HALF_WIDTH_95 * s for s in x_std]
    assert items == [*zip(nodes("_hat"), x_hat, strict=True),
                     *zip(nodes("_std"), x_std, strict=True),
                     *zip(nodes("_band95"), band, strict=True), ("ns=2;s=Q.k", 0)]
