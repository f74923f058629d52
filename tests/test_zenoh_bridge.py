"""Zenoh end to end with real peers on loopback: samples in on ``evap/<id>/samples``, estimates
out on ``evap/<id>/x_hat`` in order and equal to the filter run directly; malformed payloads
are counted drops reported on ``evap/<id>/error`` that leave the session unchanged."""

from __future__ import annotations

import json
import queue

import httpx
import numpy as np
import pytest
import zenoh
from conftest import experiments, messages_on, reference_estimates, wait_for, zenoh_config

from service.settings import Settings
from service.zenoh.config import service_config


@pytest.fixture(scope="module")
def zserver(serve):
    return serve(EVAP_ZENOH="on", EVAP_DEFAULT_BACKEND="ekf")


@pytest.fixture(scope="module")
def peer(zserver):
    """A test peer connected to the service, with everything it receives on evap/** queued."""
    with zenoh.open(zenoh_config([zserver.zenoh_endpoint])) as session:
        inbox: queue.Queue = queue.Queue()
        sub = session.declare_subscriber(
            "evap/**", lambda s: inbox.put((str(s.key_expr), json.loads(s.payload.to_bytes()))))
        # The service publishes only once it knows our subscriber: probe until an estimate
        # of a probe session (fed over HTTP) reaches us.
        with httpx.Client(base_url=zserver.url, timeout=10.0) as http:
            sid = http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]

            def probe_arrived() -> bool:
                http.post(f"/sessions/{sid}/samples", json={"u": [191.7, 215.9], "y": [49.7]})
                try:
                    while True:
                        key, _ = inbox.get(timeout=0.2)
                        if key == f"evap/{sid}/x_hat":
                            return True
                except queue.Empty:
                    return False

            wait_for(probe_arrived, timeout=30.0, what="the service to see our subscriber")
            http.delete(f"/sessions/{sid}")
        yield session, inbox
        sub.undeclare()


def _collect(inbox: queue.Queue, key: str, n: int, timeout: float = 60.0) -> list[dict]:
    """The next ``n`` messages on ``key`` (others are skipped)."""
    return messages_on(inbox, key, n, timeout)


def _publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    pub = session.declare_publisher(key)
    wait_for(lambda: pub.matching_status.matching, timeout=30.0, what="the service subscriber")
    return pub


def test_samples_in_estimates_out_in_order(peer, zserver):
    session, inbox = peer
    data = experiments(1, 150, seed=3)
    sid = "zenoh-e2e"  # unknown: created with the default backend (ekf, nominal)
    pub = _publisher(session, f"evap/{sid}/samples")
    m0 = httpx.get(zserver.url + "/metrics").text
    for uk, yk in zip(data["u"][0], data["y"][0], strict=True):
        pub.put(json.dumps({"u": uk.tolist(), "y": yk.tolist()}))
    got = _collect(inbox, f"evap/{sid}/x_hat", 150)
    assert [m["k"] for m in got] == list(range(150))
    assert {m["session_id"] for m in got} == {sid} and {m["backend"] for m in got} == {"ekf"}
    ref_x, ref_std = reference_estimates("ekf", None, data["u"][0], data["y"][0])
    np.testing.assert_allclose([m["x_hat"] for m in got], ref_x, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose([m["x_std"] for m in got], ref_std, rtol=1e-12, atol=1e-9)
    with httpx.Client(base_url=zserver.url) as http:
        info = http.get(f"/sessions/{sid}").json()
    assert info["backend"] == "ekf" and info["k"] == 149
    # Counted once each: the messages received, the estimates handed to Zenoh.
    received, published = "evap_zenoh_received_total ", 'evap_zenoh_published_total{topic="x_hat"}'

    def counted() -> tuple[float, float]:
        m1 = httpx.get(zserver.url + "/metrics").text
        return tuple(_metric(m1, k) - _metric(m0, k) for k in (received, published))

    wait_for(lambda: counted() == (150, 150), timeout=10.0, what="the counters")
    pub.undeclare()


MALFORMED = [
    ("not JSON", b'{"u": [191.7, 215.9], "y": [49', "malformed_json"),
    # parsed as REST parses them (one parser): a non-finite number is an invalid field
    ("NaN literal", b'{"u": [NaN, 215.9], "y": [49.7]}', "invalid_input"),
    ("Infinity literal", b'{"u": [191.7, 215.9], "y": [Infinity]}', "invalid_input"),
    ("wrong length", b'{"u": [191.7], "y": [49.7]}', "invalid_input"),
    ("string number", b'{"u": ["191.7", 215.9], "y": [49.7]}', "invalid_input"),
    ("missing y", b'{"u": [191.7, 215.9]}', "invalid_input"),
    ("a bare number", b"42", "invalid_input"),
    ("non-finite estimate", b'{"u": [1e300, 1e300], "y": [49.0]}', "non_finite_estimate"),
    # legal JSON, but over EVAP_MAX_BODY_BYTES (1 MiB): refused by its size, never copied
    ("oversized payload", b'{"u": [191.7, 215.9], "y": [49.7]' + b" " * (1 << 20) + b"}",
     "body_too_large"),
    # one sample more than EVAP_MAX_BATCH_SAMPLES (1000): refused before any is built
    ("batch too large", json.dumps({"samples": [{"u": [191.7, 215.9], "y": [49.7]}] * 1001})
     .encode(), "batch_too_large"),
]


def _metric(text: str, line_start: str) -> float:
    for line in text.splitlines():
        if line.startswith(line_start):
            return float(line.rpartition(" ")[2])
    return 0.0


@pytest.mark.parametrize(("case", "payload", "kind"), MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_payload_is_a_counted_drop_reported_on_error(peer, zserver, case, payload,
                                                               kind):
    session, inbox = peer
    sid = "zbad-" + case.replace(" ", "-")
    good = [{"u": [191.7, 215.9], "y": [49.9]}, {"u": [211.7, 195.9], "y": [50.3]}]
    pub = _publisher(session, f"evap/{sid}/samples")
    pub.put(json.dumps(good[0]))
    first = _collect(inbox, f"evap/{sid}/x_hat", 1)[0]
    with httpx.Client(base_url=zserver.url) as http:
        m0 = http.get("/metrics").text
        pub.put(payload)
        err = _collect(inbox, f"evap/{sid}/error", 1)[0]
        assert err["session_id"] == sid and err["error"] == kind and err["detail"]
        pub.put(json.dumps(good[1]))
        second = _collect(inbox, f"evap/{sid}/x_hat", 1)[0]
        m1 = http.get("/metrics").text
    # Unchanged by the bad message: the next estimate is k = 1, as if it was never sent.
    assert (first["k"], second["k"]) == (0, 1)
    ref_x, _ = reference_estimates("ekf", None, np.array([g["u"] for g in good]),
                                   np.array([g["y"] for g in good]))
    np.testing.assert_allclose(second["x_hat"], ref_x[1], rtol=1e-12, atol=1e-9)
    line = f'evap_zenoh_dropped_total{{reason="{kind}"}}'
    assert _metric(m1, line) - _metric(m0, line) == 1
    pub.undeclare()


def test_http_and_zenoh_samples_of_one_session_share_one_sequence(peer, zserver):
    session, inbox = peer
    sid = "mixed-1"
    data = experiments(1, 40, seed=9)
    u, y = data["u"][0], data["y"][0]
    with httpx.Client(base_url=zserver.url) as http:
        http.post("/sessions", json={"backend": "ekf_augmented", "session_id": sid})
        pub = _publisher(session, f"evap/{sid}/samples")
        for k in range(40):  # alternate transports, each sample after the previous estimate
            if k % 2 == 0:
                pub.put(json.dumps({"u": u[k].tolist(), "y": y[k].tolist()}))
            else:
                http.post(f"/sessions/{sid}/samples", json={"u": u[k].tolist(),
                                                            "y": y[k].tolist()})
            assert _collect(inbox, f"evap/{sid}/x_hat", 1)[0]["k"] == k
        info = http.get(f"/sessions/{sid}").json()
    ref_x, _ = reference_estimates("ekf_augmented", None, u, y)
    np.testing.assert_allclose(info["estimate"]["x_hat"], ref_x[-1], rtol=1e-12, atol=1e-9)
    pub.undeclare()


def test_config_keeps_loopback_and_multicast_off(tmp_path, monkeypatch):
    for k in ("EVAP_ZENOH_LISTEN", "EVAP_ZENOH_CONNECT", "EVAP_ZENOH_MULTICAST",
              "EVAP_ZENOH_CONFIG", "EVAP_ZENOH_MODE"):
        monkeypatch.delenv(k, raising=False)
    conf = service_config(Settings())
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("connect/endpoints")) == []
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "peer"
    # A JSON5 file gives everything else; the EVAP_ZENOH_* settings still win.
    path = tmp_path / "zenoh.json5"
    path.write_text('{ // comment\n scouting: { gossip: { enabled: false } },\n'
                    ' listen: { endpoints: ["tcp/127.0.0.1:9"] } }\n')
    monkeypatch.setenv("EVAP_ZENOH_CONFIG", str(path))
    monkeypatch.setenv("EVAP_ZENOH_CONNECT", "tcp/127.0.0.1:7001, tcp/127.0.0.1:7002")
    monkeypatch.setenv("EVAP_ZENOH_MODE", "client")
    conf = service_config(Settings())
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7001",
                                                              "tcp/127.0.0.1:7002"]
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
