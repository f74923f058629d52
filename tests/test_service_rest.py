"""The REST contract of SPEC 6 on a real uvicorn, and every bad input of it.

Each bad input must be a 4xx ``{"error", "detail"}`` that leaves the session as it was: its
``k`` and last estimate are unchanged, and the next good sample gives exactly the estimate a
filter that never saw the bad input gives.
"""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from filters.ekf import EKF
from plants import evaporator as plant

GOOD = [{"u": [191.713, 215.888], "y": [49.9]}, {"u": [211.7, 195.9], "y": [50.3]},
        {"u": [171.7, 235.9], "y": [49.1]}, {"u": [191.7, 235.9], "y": [48.7]}]
HUGE_U = {"u": [1e300, 1e300], "y": [49.0]}  # finite input, the RK4 prediction overflows


@pytest.fixture(scope="module")
def http(ekf_server):
    with httpx.Client(base_url=ekf_server.url, timeout=30.0) as c:
        yield c


def post_raw(http: httpx.Client, path: str, text: str) -> httpx.Response:
    return http.post(path, content=text, headers={"content-type": "application/json"})


def new_session(http: httpx.Client, **body) -> str:
    r = http.post("/sessions", json={"backend": "ekf", **body})
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def direct(samples: list[dict], params=None) -> list:
    """Estimates of an EKF fed ``samples`` directly (the reference, no service)."""
    f = EKF(params)
    return [f.step(np.array(s["u"]), np.array(s["y"])) for s in samples]


def test_create_defaults_and_explicit_fields(http):
    r = http.post("/sessions", json={"backend": "ekf"})
    assert r.status_code == 201
    body = r.json()
    assert body["backend"] == "ekf" and body["k"] == -1
    assert len(body["session_id"]) == 32  # uuid4 hex
    assert body["params"] == dict(zip(plant.PARAM_NAMES, plant.NOMINAL, strict=True))

    r = http.post("/sessions", json={"backend": "ekf_augmented", "session_id": "plant-7",
                                     "params": {"UA2": 7.5, "M": 21.0}})
    assert r.status_code == 201
    body = r.json()
    assert body["session_id"] == "plant-7" and body["backend"] == "ekf_augmented"
    expected = dict(zip(plant.PARAM_NAMES, plant.NOMINAL, strict=True)) | {"UA2": 7.5, "M": 21.0}
    assert body["params"] == expected
    assert http.get("/sessions/plant-7").json()["params"] == expected
    assert "plant-7" in http.get("/sessions").json()["sessions"]


def test_one_sample_batch_and_get_match_the_filter(http):
    sid = new_session(http, params={"UA2": 6.0})
    p = plant.param_vector({"UA2": 6.0})
    ref = direct(GOOD, p)
    r = http.post(f"/sessions/{sid}/samples", json=GOOD[0])
    assert r.status_code == 200
    one = r.json()
    assert one["k"] == 0
    np.testing.assert_allclose(one["x_hat"], ref[0].x_hat, rtol=0, atol=1e-12)
    np.testing.assert_allclose(one["x_std"], ref[0].x_std, rtol=0, atol=1e-12)
    r = http.post(f"/sessions/{sid}/samples", json={"samples": GOOD[1:]})
    assert r.status_code == 200
    est = r.json()["estimates"]
    assert [e["k"] for e in est] == [1, 2, 3]
    np.testing.assert_allclose([e["x_hat"] for e in est], [e.x_hat for e in ref[1:]], atol=1e-12)
    info = http.get(f"/sessions/{sid}").json()
    assert info["k"] == 3 and info["pending"] == 0
    assert info["estimate"] == est[-1]
    assert info["created_at"] <= info["last_seen_at"]


def test_delete_then_unknown(http):
    sid = new_session(http)
    assert http.delete(f"/sessions/{sid}").status_code == 204
    for r in (http.get(f"/sessions/{sid}"), http.delete(f"/sessions/{sid}"),
              http.post(f"/sessions/{sid}/samples", json=GOOD[0])):
        assert r.status_code == 404
        assert r.json()["error"] == "unknown_session" and sid in r.json()["detail"]


def test_duplicate_session_id_is_409_and_keeps_the_first(http):
    sid = new_session(http, session_id="dup-1")
    http.post(f"/sessions/{sid}/samples", json=GOOD[0])
    r = http.post("/sessions", json={"backend": "ekf_augmented", "session_id": "dup-1"})
    assert r.status_code == 409 and r.json()["error"] == "session_exists"
    info = http.get("/sessions/dup-1").json()
    assert info["backend"] == "ekf" and info["k"] == 0


# Bad sample bodies, as raw text (NaN/Infinity are not JSON, so they cannot be built with json=).
BAD_SAMPLES = [
    ("u too short", '{"u": [191.7], "y": [49.7]}', 422, "invalid_input", "u"),
    ("u too long", '{"u": [191.7, 215.9, 1.0], "y": [49.7]}', 422, "invalid_input", "u"),
    ("y too long", '{"u": [191.7, 215.9], "y": [49.7, 1.0]}', 422, "invalid_input", "y"),
    ("y missing", '{"u": [191.7, 215.9]}', 422, "invalid_input", "y"),
    ("NaN literal", '{"u": [NaN, 215.9], "y": [49.7]}', 422, "invalid_input", "u.0"),
    ("Infinity literal", '{"u": [191.7, Infinity], "y": [49.7]}', 422, "invalid_input", "u.1"),
    ("-Infinity in y", '{"u": [191.7, 215.9], "y": [-Infinity]}', 422, "invalid_input", "y.0"),
    ("overflowing number", '{"u": [1e400, 215.9], "y": [49.7]}', 422, "invalid_input", "u.0"),
    ("string number", '{"u": ["191.7", 215.9], "y": [49.7]}', 422, "invalid_input", "u.0"),
    ("boolean", '{"u": [true, 215.9], "y": [49.7]}', 422, "invalid_input", "u.0"),
    ("null", '{"u": [191.7, null], "y": [49.7]}', 422, "invalid_input", "u.1"),
    ("u not a list", '{"u": 191.7, "y": [49.7]}', 422, "invalid_input", "u"),
    ("extra field", '{"u": [191.7, 215.9], "y": [49.7], "z": 1}', 422, "invalid_input", "z"),
    ("not JSON", '{"u": [191.7, 215.9], "y": [49.7', 400, "malformed_json", "JSON"),
    ("empty body", "", 400, "malformed_json", "JSON"),
    ("a list", "[1, 2, 3]", 422, "invalid_input", ""),
    ("empty batch", '{"samples": []}', 422, "invalid_input", "samples"),
    ("NaN inside a batch", '{"samples": [{"u": [191.7, 215.9], "y": [49.7]}, '
                           '{"u": [191.7, 215.9], "y": [NaN]}]}', 422, "invalid_input",
     "samples.1.y.0"),
    ("batch too large", '{"samples": [' + ", ".join(['{"u": [191.7, 215.9], "y": [49.7]}'] * 51)
     + "]}", 413, "batch_too_large", "50"),
    ("non-finite estimate", '{"u": [1e300, 1e300], "y": [49.0]}', 422, "non_finite_estimate",
     "not applied"),
]


@pytest.mark.parametrize(("case", "text", "status", "kind", "names"), BAD_SAMPLES,
                         ids=[c[0] for c in BAD_SAMPLES])
def test_bad_sample_is_4xx_and_leaves_the_session_unchanged(http, case, text, status, kind,
                                                            names):
    sid = new_session(http)
    http.post(f"/sessions/{sid}/samples", json={"samples": GOOD[:2]})
    before = http.get(f"/sessions/{sid}").json()

    r = post_raw(http, f"/sessions/{sid}/samples", text)
    assert r.status_code == status, r.text
    body = r.json()
    assert body["error"] == kind
    assert names in body["detail"]
    assert "NaN" not in body["detail"] and "1e400" not in body["detail"]  # input never echoed

    after = http.get(f"/sessions/{sid}").json()
    assert after["k"] == before["k"] == 1
    assert after["estimate"] == before["estimate"]
    # The next good sample continues as if the bad one had never been sent.
    r = http.post(f"/sessions/{sid}/samples", json=GOOD[2])
    ref = direct(GOOD[:3])[2]
    assert r.json()["k"] == 2
    np.testing.assert_allclose(r.json()["x_hat"], ref.x_hat, rtol=0, atol=1e-12)


def test_non_finite_estimate_in_a_batch_applies_the_samples_before_it(http):
    sid = new_session(http)
    r = http.post(f"/sessions/{sid}/samples", json={"samples": [GOOD[0], GOOD[1], HUGE_U,
                                                                 GOOD[2]]})
    assert r.status_code == 422 and r.json()["error"] == "non_finite_estimate"
    assert "sample 2 of the request" in r.json()["detail"]
    info = http.get(f"/sessions/{sid}").json()
    assert info["k"] == 1  # samples 0 and 1 applied; 2 refused; 3 (after it) not applied
    ref = direct(GOOD[:2])
    np.testing.assert_allclose(info["estimate"]["x_hat"], ref[1].x_hat, atol=1e-12)


BAD_CREATES = [
    ("unknown backend", '{"backend": "kalman"}', 422, "invalid_input", "backend"),
    ("unknown parameter", '{"backend": "ekf", "params": {"UA3": 1.0}}', 422, "invalid_params",
     "UA3"),
    ("zero parameter", '{"backend": "ekf", "params": {"M": 0}}', 422, "invalid_params", "M"),
    ("negative parameter", '{"backend": "ekf", "params": {"UA2": -6.84}}', 422,
     "invalid_params", "UA2"),
    ("NaN parameter", '{"backend": "ekf", "params": {"UA2": NaN}}', 422, "invalid_input",
     "params.UA2"),
    ("infinite parameter", '{"backend": "ekf", "params": {"UA2": 1e999}}', 422,
     "invalid_input", "params.UA2"),
    ("string parameter", '{"backend": "ekf", "params": {"UA2": "6.84"}}', 422, "invalid_input",
     "params.UA2"),
    ("params not an object", '{"backend": "ekf", "params": [1, 2]}', 422, "invalid_input",
     "params"),
    ("id with a slash", '{"backend": "ekf", "session_id": "a/b"}', 422, "invalid_input",
     "session_id"),
    ("id with a wildcard", '{"backend": "ekf", "session_id": "a*"}', 422, "invalid_input",
     "session_id"),
    ("meta_filter without a model", '{"backend": "meta_filter"}', 503, "model_not_loaded",
     "not found"),
    ("not JSON", '{"backend": ', 400, "malformed_json", "JSON"),
]


@pytest.mark.parametrize(("case", "text", "status", "kind", "names"), BAD_CREATES,
                         ids=[c[0] for c in BAD_CREATES])
def test_bad_create_is_4xx_and_creates_nothing(http, case, text, status, kind, names):
    n_before = len(http.get("/sessions").json()["sessions"])
    r = post_raw(http, "/sessions", text)
    assert r.status_code == status, r.text
    assert r.json()["error"] == kind and names in r.json()["detail"]
    assert len(http.get("/sessions").json()["sessions"]) == n_before


def test_health_ready_docs(http):
    assert http.get("/healthz").json() == {"status": "ok"}
    r = http.get("/readyz")  # no model: not ready, and it says why
    assert r.status_code == 503
    assert r.json()["model"]["loaded"] is False and "not found" in r.json()["model"]["error"]
    assert r.json()["backends"] == ["ekf", "ekf_augmented"]
    assert http.get("/docs").status_code == 200
    paths = http.get("/openapi.json").json()["paths"]
    assert {"/sessions", "/sessions/{session_id}", "/sessions/{session_id}/samples",
            "/healthz", "/readyz", "/metrics"} <= set(paths)


def _metric(text: str, name: str, **labels: str) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
    for line in text.splitlines():
        if line.startswith(name + "{") or line.startswith(name + " "):
            key, _, value = line.rpartition(" ")
            got = key[len(name):].strip("{}")
            if ",".join(sorted(got.split(","))) == want:
                return float(value)
    return 0.0


def test_metrics_count_samples_errors_and_sessions(http):
    m0 = http.get("/metrics").text
    sid = new_session(http, session_id="metrics-1")
    http.post(f"/sessions/{sid}/samples", json={"samples": GOOD})
    post_raw(http, f"/sessions/{sid}/samples", '{"u": [NaN, 1], "y": [1]}')
    http.get("/sessions/nope")
    m1 = http.get("/metrics").text

    def d(name: str, **labels: str) -> float:
        return _metric(m1, name, **labels) - _metric(m0, name, **labels)

    assert d("evap_samples_total", backend="ekf", transport="http") == 4
    assert d("evap_errors_total", kind="invalid_input", transport="http") == 1
    assert d("evap_errors_total", kind="unknown_session", transport="http") == 1
    assert d("evap_active_sessions", backend="ekf") == 1
    assert d("evap_step_seconds_count", backend="ekf") == 4  # one step call per sample here
