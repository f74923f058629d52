"""The clients against a real service: EvapClient's calls and typed exceptions, replay's
running RMSE over HTTP and Zenoh, subscribe's printed estimates."""

from __future__ import annotations

import json
import subprocess
import sys

import httpx
import numpy as np
import pytest
from conftest import ROOT, experiments, reference_estimates, wait_for

from clients import client as cl
from plants import evaporator as plant


@pytest.fixture(scope="module")
def server(serve):
    return serve(EVAP_ZENOH="on", EVAP_DEFAULT_BACKEND="ekf", EVAP_MAX_BATCH_SAMPLES="20")


@pytest.fixture()
def c(server):
    with cl.EvapClient(server.url) as client:
        yield client


@pytest.mark.parametrize(("status", "kind", "cls"), [
    (422, "invalid_input", cl.InvalidInputError),
    (400, "malformed_json", cl.InvalidInputError),
    (422, "invalid_params", cl.InvalidParamsError),
    (422, "unknown_backend", cl.UnknownBackendError),
    (422, "non_finite_estimate", cl.NonFiniteEstimateError),
    (413, "batch_too_large", cl.BatchTooLargeError),
    (404, "unknown_session", cl.UnknownSessionError),
    (409, "session_exists", cl.SessionExistsError),
    (503, "model_not_loaded", cl.ModelNotLoadedError),
    (503, "too_many_sessions", cl.TooManySessionsError),
    (429, "backlog_full", cl.BackloggedError),
    (503, "shutting_down", cl.ServiceUnavailableError),
    (500, "internal", cl.ServerError),
    (404, None, cl.UnknownSessionError),  # no JSON body: by status
    (502, None, cl.ServerError),
    (418, None, cl.EvapClientError),
])
def test_error_mapping(status, kind, cls):
    body = json.dumps({"error": kind, "detail": "why"}) if kind else "<html>oops</html>"
    err = cl.error_from_response(httpx.Response(status, text=body))
    assert type(err) is cls and err.status == status and err.kind == kind


def test_client_calls(c):
    info = c.create("ekf_augmented", params={"UA2": 7.0}, session_id="client-1")
    assert info["backend"] == "ekf_augmented" and info["params"]["UA2"] == 7.0
    assert "client-1" in c.sessions()
    data = experiments(1, 30, seed=4)
    u, y = data["u"][0], data["y"][0]
    one = c.post("client-1", u[0], y[0])
    many = c.post_many("client-1", u[1:20], y[1:20]) + c.post_many("client-1", u[20:], y[20:])
    ref_x, ref_std = reference_estimates("ekf_augmented", plant.param_vector({"UA2": 7.0}), u, y)
    got = [one, *many]
    assert [g["k"] for g in got] == list(range(30))
    np.testing.assert_allclose([g["x_hat"] for g in got], ref_x, rtol=1e-12, atol=1e-9)
    assert c.get("client-1")["estimate"] == got[-1]
    c.delete("client-1")
    assert "client-1" not in c.sessions()


def test_client_typed_exceptions(c):
    sid = c.create("ekf")["session_id"]
    cases = [
        (lambda: c.get("no-such"), cl.UnknownSessionError),
        (lambda: c.create("ekf", session_id=sid), cl.SessionExistsError),
        (lambda: c.create("ekf", params={"M": -1.0}), cl.InvalidParamsError),
        (lambda: c.create("meta_filter"), cl.ModelNotLoadedError),
        (lambda: c.create("kalman"), cl.InvalidInputError),
        (lambda: c.post(sid, [1.0, float("nan")], [1.0]), cl.InvalidInputError),  # client-side
        (lambda: c.post(sid, [1.0], [1.0]), cl.InvalidInputError),
        (lambda: c.post_many(sid, np.ones((21, 2)), np.ones((21, 1))), cl.BatchTooLargeError),
        (lambda: c.post(sid, [1e300, 1e300], [49.0]), cl.NonFiniteEstimateError),
    ]
    for call, cls in cases:
        with pytest.raises(cls) as info:
            call()
        assert info.value.detail
    assert c.get(sid)["k"] == -1  # nothing above changed the session


def _run(*args: str, timeout: float = 180.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize(("via", "oracle"), [("http", True), ("zenoh", False)])
def test_replay_prints_the_running_rmse(server, tmp_path, via, oracle):
    from training.io import save_experiments

    data = experiments(3, 60, seed=8)
    path = tmp_path / "set.npz"
    save_experiments(path, data)
    args = ["clients.replay", "--test-set", str(path), "--instance", "2", "--via", via,
            "--rate", "0", "--url", server.url, "--connect", server.zenoh_endpoint,
            "--backend", "ekf", "--every", "20"]
    r = _run(*args, *(["--oracle"] if oracle else []))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert [line.split()[0] for line in lines[:-1]] == ["k=19", "k=39", "k=59"]
    summary = json.loads(lines[-1])
    ref_x, _ = reference_estimates("ekf", data["params"][2] if oracle else None,
                                   data["u"][2], data["y"][2])
    for truth in ("x", "x_noiseless"):
        expected = np.sqrt(((ref_x - data[truth][2]) ** 2).mean(axis=0))
        np.testing.assert_allclose(summary["rmse"][truth], expected, rtol=1e-9)
    assert summary["samples"] == 60 and summary["via"] == via


def test_subscribe_prints_estimates(server):
    proc = subprocess.Popen([sys.executable, "-m", "clients.subscribe", "--connect",
                             server.zenoh_endpoint, "--count", "3"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with cl.EvapClient(server.url) as c:
            sid = c.create("ekf")["session_id"]
            # Its subscription reaches the service at some point: post until it has 3.
            wait_for(lambda: c.post(sid, [191.7, 215.9], [49.7]) and proc.poll() is not None,
                     timeout=60.0, what="subscribe to print 3 estimates and exit")
        out = proc.stdout.read().splitlines()
    finally:
        proc.kill() if proc.poll() is None else None
    assert proc.returncode == 0
    msgs = [json.loads(line) for line in out]
    assert len(msgs) == 3
    assert all(m["key"] == f"evap/{sid}/x_hat" and m["session_id"] == sid for m in msgs)
    ks = [m["k"] for m in msgs]
    assert ks == list(range(ks[0], ks[0] + 3))  # consecutive, in order
