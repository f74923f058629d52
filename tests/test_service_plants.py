"""The service serves every plant class it is given (SPEC 11.2), on a real uvicorn.

A ``quadruple_tank`` session answers what the project's filters answer run directly on the
same seeded instance: the EKF with the instance's parameters (the oracle) through filterpy's
EKF equations, the meta-filter through ``training.evaluate``'s streaming path; over REST and
over Zenoh (a session created by its first sample, which names its class). Samples of the
wrong lengths, unknown classes and models of another class are refused, saying which.
"""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
import torch
from conftest import ROOT, messages_on, sample_publisher, start_server, zenoh_peer

from plants import registry

QT = registry.builtin("quadruple_tank")
EVAP = registry.builtin("evaporator")
QT_MODEL = ROOT / "models" / "quadruple_tank.pt"
T = 60


def qt_instance(seed: int) -> dict[str, np.ndarray]:
    """One seeded quadruple-tank instance of the class's prior (PRBS inputs), T samples."""
    from training.simulate import class_prior, sample_instances

    data = sample_instances(1, T, torch.Generator().manual_seed(seed),
                            class_prior("quadruple_tank", inputs="prbs"))
    return {k: v[0].numpy() for k, v in data.items() if isinstance(v, torch.Tensor)}


def evaluate_meta_filter(d: dict) -> tuple[np.ndarray, np.ndarray]:
    """x_hat, x_std (T, 4) of the shipped model on instance ``d`` through
    ``training.evaluate``'s streaming path (no service)."""
    from training.evaluate import Options, _meta_filter, run_backend

    data = {k: d[k][None] for k in ("u", "y", "x", "params")}
    run = run_backend("meta_filter", lambda p: _meta_filter(p, Options(QT_MODEL, plant=QT)),
                      data, progress=False)
    return run.x_hat[0], run.x_std[0]


def stream_over_zenoh(session, inbox, sid: str, d: dict, n: int, backend: str) -> list[dict]:
    """The first ``n`` samples of ``d`` on evap/<sid>/samples, the first naming the class and
    ``backend`` (they create the session); the n estimates that come back."""
    pub = sample_publisher(session, f"evap/{sid}/samples")
    for k in range(n):
        msg = {"u": d["u"][k].tolist(), "y": d["y"][k].tolist()}
        if k == 0:
            msg.update(plant="quadruple_tank", backend=backend)
        pub.put(json.dumps(msg))
    return messages_on(inbox, f"evap/{sid}/x_hat", n)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = start_server(tmp_path_factory.mktemp("plants"),
                     EVAP_MODELS=f"quadruple_tank={QT_MODEL}")
    yield s
    s.stop()


def test_get_plants_lists_each_class_with_its_names_units_band_and_backends(server):
    got = httpx.get(server.url + "/plants").json()["plants"]
    by = {p["name"]: p for p in got}
    assert set(by) == {"evaporator", "quadruple_tank"}
    qt = by["quadruple_tank"]
    assert [(v["name"], v["unit"], v["low"], v["high"]) for v in qt["states"]] == \
        [(f"h{i}", "cm", 0.0, 40.0) for i in range(1, 5)]
    assert [v["name"] for v in qt["inputs"]] == ["v1", "v2"]
    assert [v["name"] for v in qt["outputs"]] == ["y1", "y2"]
    assert qt["input_band"] == {"u_low": [2.0, 2.0], "u_high": [4.0, 4.0]}  # u_s +/- 1 V
    assert qt["params"]["kc"] == {"nominal": 0.5, "spread": 0.0}
    assert qt["fingerprint"] == QT.fingerprint and qt["Ts"] == 5.0
    assert sorted(qt["backends"]) == ["ekf", "ekf_augmented", "meta_filter"]
    assert qt["model"]["path"] == str(QT_MODEL) and qt["model_error"] is None
    evap = by["evaporator"]  # this server has no evaporator model: the EKFs only
    assert evap["default"] and not qt["default"]
    assert sorted(evap["backends"]) == ["ekf", "ekf_augmented"]
    assert "not found" in evap["model_error"]
    assert [(v["name"], v["unit"]) for v in evap["states"]] == [("X2", "%"), ("P2", "kPa")]


def test_a_qt_ekf_session_with_the_instance_params_is_the_oracle_ekf(server):
    """Against filterpy's EKF equations (filters.ekf's engine='filterpy'), run here."""
    from filters.ekf import EKF

    d = qt_instance(101)
    params = dict(zip(QT.param_names, d["params"].tolist(), strict=True))
    with httpx.Client(base_url=server.url, timeout=30) as c:
        r = c.post("/sessions", json={"plant": "quadruple_tank", "backend": "ekf",
                                      "params": params})
        assert r.status_code == 201, r.text
        body = r.json()
        assert body["plant"] == "quadruple_tank" and body["params"] == params
        sid = body["session_id"]
        got = c.post(f"/sessions/{sid}/samples", json={"samples": [
            {"u": u.tolist(), "y": y.tolist()} for u, y in zip(d["u"], d["y"], strict=True)]})
        assert got.status_code == 200, got.text
        est = got.json()["estimates"]
        info = c.get(f"/sessions/{sid}").json()
    ref = EKF(d["params"], plant=QT, engine="filterpy")
    want = [ref.step(u, y) for u, y in zip(d["u"], d["y"], strict=True)]
    np.testing.assert_allclose([e["x_hat"] for e in est], [w.x_hat for w in want],
                               rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose([e["x_std"] for e in est], [w.x_std for w in want],
                               rtol=1e-9, atol=1e-9)
    assert len(est[0]["x_hat"]) == 4 and info["plant"] == "quadruple_tank"
    # and it is a good estimate: close to the true state where only h1, h2 are measured
    err = np.array([e["x_hat"] for e in est])[20:] - d["x"][20:]
    assert np.sqrt((err ** 2).mean(axis=0)).max() < 1.0


def test_a_qt_meta_filter_session_answers_what_training_evaluate_answers(server):
    d = qt_instance(202)
    with httpx.Client(base_url=server.url, timeout=30) as c:
        sid = c.post("/sessions", json={"plant": "quadruple_tank",
                                        "backend": "meta_filter"}).json()["session_id"]
        est = [c.post(f"/sessions/{sid}/samples",
                      json={"u": u.tolist(), "y": y.tolist()}).json()
               for u, y in zip(d["u"], d["y"], strict=True)]
    x_hat, x_std = evaluate_meta_filter(d)
    np.testing.assert_allclose([e["x_hat"] for e in est], x_hat, atol=1e-4, rtol=0)
    np.testing.assert_allclose([e["x_std"] for e in est], x_std, atol=1e-4, rtol=0)
    assert all(e["in_support"] for e in est)  # PRBS within u_s +/- 1 V


def test_samples_of_the_wrong_lengths_or_class_are_refused_naming_them(server):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        sid = c.post("/sessions", json={"plant": "quadruple_tank",
                                        "backend": "ekf"}).json()["session_id"]
        r = c.post(f"/sessions/{sid}/samples", json={"u": [3.0, 3.0], "y": [6.1]})
        assert r.status_code == 422
        assert r.json()["error"] == "invalid_input"
        assert "y: 1 values" in r.json()["detail"] and "y1 [V], y2 [V]" in r.json()["detail"]
        r = c.post(f"/sessions/{sid}/samples", json={"samples": [
            {"u": [3.0, 3.0], "y": [6.1, 6.4]}, {"u": [3.0], "y": [6.1, 6.4]}]})
        assert r.status_code == 422 and "samples[1].u" in r.json()["detail"]
        r = c.post(f"/sessions/{sid}/samples",
                   json={"u": [3.0, 3.0], "y": [6.1, 6.4], "plant": "evaporator"})
        assert r.status_code == 422 and "'quadruple_tank'" in r.json()["detail"]
        assert c.get(f"/sessions/{sid}").json()["k"] == -1  # nothing was applied
        ok = c.post(f"/sessions/{sid}/samples", json={"u": [3.0, 3.0], "y": [6.1, 6.4]})
        assert ok.status_code == 200 and ok.json()["k"] == 0
        evap = c.post("/sessions", json={"backend": "ekf"}).json()
        assert evap["plant"] == "evaporator"  # EVAP_DEFAULT_PLANT
        r = c.post(f"/sessions/{evap['session_id']}/samples",
                   json={"u": [3.0, 3.0], "y": [6.1, 6.4]})
        assert r.status_code == 422 and "P2 [kPa]" in r.json()["detail"]
        r = c.post("/sessions", json={"plant": "reactor"})
        assert r.status_code == 422 and r.json()["error"] == "unknown_plant"
        assert "evaporator, quadruple_tank" in r.json()["detail"]
        r = c.post("/sessions", json={"plant": "quadruple_tank", "params": {"UA2": 7.0}})
        assert r.status_code == 422 and r.json()["error"] == "invalid_params"


def test_a_zenoh_sample_naming_its_class_creates_a_session_of_it(server):
    """The first sample of an unknown session carries ``plant`` and ``backend``; the
    estimates on evap/<id>/x_hat are the class's, equal to the oracle EKF's run here."""
    from filters.ekf import EKF

    d = qt_instance(303)
    n = 20
    with zenoh_peer(server, "evap/**") as (session, inbox):
        bad = sample_publisher(session, "evap/tank-bad/samples")
        bad.put(json.dumps({"u": [3.0, 3.0], "y": [6.1], "plant": "quadruple_tank"}))
        err = messages_on(inbox, "evap/tank-bad/error", 1)[0]
        assert err["error"] == "invalid_input" and "y1 [V], y2 [V]" in err["detail"]
        got = stream_over_zenoh(session, inbox, "tank-7", d, n, "ekf")
    assert {m["plant"] for m in got} == {"quadruple_tank"}
    assert [m["k"] for m in got] == list(range(n))
    ref = EKF(None, plant=QT)  # nominal parameters: the session was created without any
    want = [ref.step(u, y).x_hat for u, y in zip(d["u"][:n], d["y"][:n], strict=True)]
    np.testing.assert_allclose([m["x_hat"] for m in got], want, rtol=1e-9, atol=1e-9)
    assert httpx.get(server.url + "/sessions/tank-bad").status_code == 404  # none created
    info = httpx.get(server.url + "/sessions/tank-7").json()
    assert (info["plant"], info["backend"], info["k"]) == ("quadruple_tank", "ekf", n - 1)


def test_a_qt_meta_filter_session_over_zenoh_answers_what_training_evaluate_answers(server):
    d = qt_instance(505)
    with zenoh_peer(server) as (session, inbox):
        got = stream_over_zenoh(session, inbox, "tank-9", d, T, "meta_filter")
    assert [m["k"] for m in got] == list(range(T))
    x_hat, x_std = evaluate_meta_filter(d)
    np.testing.assert_allclose([m["x_hat"] for m in got], x_hat, atol=1e-4, rtol=0)
    np.testing.assert_allclose([m["x_std"] for m in got], x_std, atol=1e-4, rtol=0)


def test_a_qt_session_survives_a_restart_with_its_class(tmp_path):
    """The snapshot carries the class: after a restart the session is a quadruple-tank one
    and goes on exactly where an uninterrupted EKF would be."""
    from filters.ekf import EKF

    d = qt_instance(404)
    env = {"EVAP_STATE": f"sqlite:///{tmp_path / 'state.sqlite'}", "EVAP_ZENOH": "off"}
    rows = [{"u": u.tolist(), "y": y.tolist()} for u, y in zip(d["u"], d["y"], strict=True)]
    s = start_server(tmp_path, **env)
    try:
        with httpx.Client(base_url=s.url, timeout=30) as c:
            c.post("/sessions", json={"plant": "quadruple_tank", "backend": "ekf",
                                      "session_id": "tank"})
            c.post("/sessions/tank/samples", json={"samples": rows[:30]})
    finally:
        assert s.stop() == 0
    s = start_server(tmp_path, **env)
    try:
        with httpx.Client(base_url=s.url, timeout=30) as c:
            info = c.get("/sessions/tank").json()
            assert (info["plant"], info["k"]) == ("quadruple_tank", 29)
            rest = c.post("/sessions/tank/samples", json={"samples": rows[30:]}).json()
            view = c.get("/dashboard/api/view", params={"session_id": "tank"}).json()
    finally:
        s.stop()
    ref = EKF(None, plant=QT)
    want = [ref.step(u, y) for u, y in zip(d["u"], d["y"], strict=True)]
    np.testing.assert_allclose([e["x_hat"] for e in rest["estimates"]],
                               [w.x_hat for w in want[30:]], rtol=1e-12, atol=1e-12)
    h = view["history"]
    assert (len(h["u"][0]), len(h["y"][0]), len(h["x_hat"][0])) == (2, 2, 4)
    np.testing.assert_allclose(h["y"], d["y"], rtol=0, atol=0)  # the ring kept every sample


def test_a_model_of_another_class_is_refused_saying_which(tmp_path):
    evap_model = ROOT / "models" / "meta_filter.pt"
    s = start_server(tmp_path, EVAP_ZENOH="off", EVAP_MODELS=f"quadruple_tank={evap_model}")
    try:
        qt = {p["name"]: p for p in httpx.get(s.url + "/plants").json()["plants"]}[
            "quadruple_tank"]
        assert "meta_filter" not in qt["backends"]
        assert "a model of the class 'evaporator', not 'quadruple_tank'" in qt["model_error"]
        r = httpx.post(s.url + "/sessions", json={"plant": "quadruple_tank",
                                                  "backend": "meta_filter"})
        assert r.status_code == 503 and "'quadruple_tank'" in r.json()["detail"]
    finally:
        s.stop()


def test_settings_that_name_no_served_class_stop_the_start(tmp_path):
    import subprocess
    import sys

    for env, says in ((dict(EVAP_PLANTS="evaporator,reactor"), "unknown plant class"),
                      (dict(EVAP_DEFAULT_PLANT="quadruple_tank", EVAP_PLANTS="evaporator"),
                       "EVAP_DEFAULT_PLANT"),
                      (dict(EVAP_MODELS="reactor=/x.pt"), "not served")):
        proc = subprocess.run(
            [sys.executable, "-m", "uvicorn", "service.app:app", "--port", "0"],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
            env={"PATH": "/usr/bin:/bin", "EVAP_ZENOH": "off", "EVAP_STATE": "off", **env})
        assert proc.returncode != 0, env
        assert says in proc.stdout + proc.stderr, (env, proc.stderr[-2000:])


def test_a_swap_to_a_model_of_another_class_is_refused(server):
    r = httpx.post(server.url + "/admin/model", timeout=60,
                   json={"path": str(ROOT / "models" / "meta_filter.pt"),
                         "plant": "quadruple_tank"})
    assert r.status_code == 422 and r.json()["error"] == "model_rejected"
    assert "a model of the class 'evaporator', not 'quadruple_tank'" in r.json()["detail"]
    qt = {p["name"]: p for p in httpx.get(server.url + "/plants").json()["plants"]}[
        "quadruple_tank"]
    assert qt["model"]["path"] == str(QT_MODEL)  # nothing changed
