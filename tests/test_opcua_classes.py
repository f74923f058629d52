"""A plant of another class through the bridge: a quadruple tank served by the simulated
plant server (real asyncua server, driven clock), the bridge as a real process, the real
service on 127.0.0.1, over REST and over Zenoh.

- The session is created with the class (``"plant": "quadruple_tank"``) and the mapped
  backend (over Zenoh named in the first message: the augmented EKF, not the service's
  default EKF): its samples have two inputs and two outputs, its estimates four states,
  written to h1_hat..h4_hat and h1_std..h4_std (one standard deviation).
- The samples the bridge sent are the simulator's for the seed (training.simulate run here,
  independently of the plant server), and the estimates written are those the service
  answers when the same samples are posted straight to a session of the class, to the bit.
- A session that exists with another class is not adopted: the bridge says to delete it and
  sends it nothing.
"""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
import torch
from asyncua import ua
from conftest import free_port, wait_for
from opcua_helpers import (
    ThreadedPlant,
    bridge_table,
    drive,
    plant_table,
    post_direct,
    quiesce,
    reconstruct,
    session_k,
    start_bridge,
)

from training.simulate import class_prior, sample_instances

SEED = 21
STATES = ("h1", "h2", "h3", "h4")


@pytest.fixture
def plant():
    p = ThreadedPlant(n=1, port=free_port(), inputs=("prbs",), seed=SEED,
                      plant="quadruple_tank")
    p.start()
    p.advance()  # a first sample, so that every node has a value
    yield p
    p.close()


@pytest.mark.parametrize("over, backend", [("rest", "ekf"), ("zenoh", "ekf_augmented")])
def test_a_quadruple_tank_plant_gets_four_estimates(tmp_path, serve, plant, over, backend):
    svc = serve(EVAP_ZENOH="off") if over == "rest" else serve()
    session = f"qt-{over}"
    path = tmp_path / "map.toml"
    path.write_text(bridge_table(plant.srv.url, svc.url if over == "rest" else
                                 svc.zenoh_endpoint)
                    + plant_table(plant, 0, session, backend))
    bridge = start_bridge(path, tmp_path / "bridge.log")
    try:
        drive(plant, 15)
        quiesce(plant)
    finally:
        assert bridge.stop() == 0, bridge.log()
    writes = plant.estimates(0)
    ks = [w["k"] for w in writes]
    assert ks == list(range(len(ks))) and len(ks) >= 15, ks
    # The samples behind the estimates are the simulator's for the seed, in order.
    U, Y = reconstruct(plant, 0, writes)
    assert (U.shape[1], Y.shape[1]) == (2, 2)
    sim = sample_instances(1, 500, torch.Generator().manual_seed(SEED),
                           class_prior("quadruple_tank", inputs="prbs"))
    index = _sample_indices(plant, writes)
    assert index == sorted(index)
    np.testing.assert_array_equal(U, sim["u"][0, index].numpy())
    np.testing.assert_array_equal(Y, sim["y"][0, index].numpy())
    # The estimates are the service's for those samples, to the bit.
    ref = post_direct(svc.url, backend, U, Y, session=f"direct-{session}",
                      plant="quadruple_tank")
    np.testing.assert_array_equal([[w[f"{x}_hat"] for x in STATES] for w in writes],
                                  [r["x_hat"] for r in ref])
    np.testing.assert_array_equal([[w[f"{x}_std"] for x in STATES] for w in writes],
                                  [r["x_std"] for r in ref])
    status = json.loads(writes[-1]["status"])
    assert (status["dropped"], status["unanswered"], status["refused"]) == (0, 0, 0)
    assert status["answered"] == ks[-1] + 1
    assert session_k(svc.url, session) == ks[-1]
    report = plant._on_loop(plant.srv.report)  # the RMSE log, per state of the class
    assert f"{len(writes)} estimates, RMSE h1 " in report and " h4 " in report, report
    info = httpx.get(f"{svc.url}/sessions/{session}", timeout=10.0).json()
    assert (info["plant"], info["backend"]) == ("quadruple_tank", backend)
    assert "as mapped" not in bridge.log()


def _sample_indices(plant: ThreadedPlant, writes: list[dict]) -> list[int]:
    """Each estimate's sample as its index in the plant's simulation (the plant server keeps
    its samples in order, from the first)."""
    times = plant._on_loop(lambda: [s[0] for s in plant.srv.steps[0].values()])
    return [min(range(len(times)), key=lambda j: abs(times[j] - w["source_time"]))
            for w in writes]


def test_a_session_of_another_class_is_not_adopted(tmp_path, serve, plant):
    """The mapped session exists as an evaporator's: the bridge says what to do and sends
    nothing to it (its samples would be refused), while it keeps sampling."""
    svc = serve(EVAP_ZENOH="off")
    r = httpx.post(f"{svc.url}/sessions", json={"session_id": "qt-taken", "backend": "ekf"},
                   timeout=10.0)
    assert r.status_code == 201 and r.json()["plant"] == "evaporator"
    path = tmp_path / "map.toml"
    path.write_text(bridge_table(plant.srv.url, svc.url)
                    + plant_table(plant, 0, "qt-taken", "ekf"))
    bridge = start_bridge(path, tmp_path / "bridge.log")
    try:
        wait_for(lambda: "exists at the service with plant class evaporator, not "
                 "quadruple_tank as mapped: delete it there" in bridge.log(), 60,
                 "the bridge's refusal of the session")
        plant.set_status(0, "y1", ua.StatusCodes.BadNoCommunication)  # a gap: a status
        plant.advance()
        wait_for(lambda: (plant.status(0) or {}).get("state") == "service_unreachable", 30,
                 "the plant's status to say so")
    finally:
        assert bridge.stop() == 0, bridge.log()
    assert plant.estimates(0) == [] and session_k(svc.url, "qt-taken") == -1
