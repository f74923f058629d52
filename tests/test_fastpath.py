"""The ASGI fast path of POST /sessions/{id}/samples answers exactly as the FastAPI route.

Two apps from ``create_app``, one with :class:`service.http.fastpath.SamplesFastPath` (as served)
and one without it (every request through FastAPI's route, the one the OpenAPI document
describes), are fed the same requests; statuses, bodies and error counters must agree."""

from __future__ import annotations

import warnings

import pytest
from starlette.exceptions import StarletteDeprecationWarning

from service.app import create_app
from service.http.fastpath import SamplesFastPath, _session_id
from service.settings import Settings
from tests.conftest import MISSING_MODEL
from tests.test_service_rest import BAD_SAMPLES, GOOD, HUGE_U

with warnings.catch_warnings():  # it asks for httpx2, which this project does not install
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from starlette.testclient import TestClient


def _client(fast: bool) -> TestClient:
    settings = Settings(model=MISSING_MODEL, zenoh=False, default_backend="ekf",
                        max_batch_samples=50)
    app = create_app(settings)
    if not fast:
        app.user_middleware = [m for m in app.user_middleware if m.cls is not SamplesFastPath]
    return TestClient(app, client=("127.0.0.1", 50000))  # loopback: served without keys


def _exchange(c: TestClient) -> list:
    """A fixed sequence of good and bad requests on one session -> every answer."""
    out = []
    r = c.post("/sessions", json={"backend": "ekf", "session_id": "s1"})
    assert r.status_code == 201, r.text
    requests = [GOOD[0], {"samples": GOOD[1:3]}]
    requests += [text for _, text, *_ in BAD_SAMPLES]
    requests += [{"samples": [GOOD[3], HUGE_U, GOOD[0]]}, GOOD[3]]
    for body in requests:
        kw = {"content": body, "headers": {"content-type": "application/json"}} \
            if isinstance(body, str) else {"json": body}
        r = c.post("/sessions/s1/samples", **kw)
        out.append((r.status_code, r.headers["content-type"], r.json()))
    r = c.post("/sessions/nope/samples", json=GOOD[0])
    out.append((r.status_code, r.headers["content-type"], r.json()))
    out.append(c.get("/sessions/s1").json()["estimate"])
    errors = sorted(line for line in c.get("/metrics").text.splitlines()
                    if line.startswith("evap_errors_total{"))
    out.append(errors)
    return out


def test_fast_path_answers_as_the_fastapi_route():
    with _client(fast=True) as fast, _client(fast=False) as slow:
        got, want = _exchange(fast), _exchange(slow)
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert g == w
    statuses = [g[0] for g in got[:-2]]
    assert statuses[:2] == [200, 200] and 413 in statuses and 404 in statuses
    assert any('kind="invalid_input"' in line for line in got[-1])


@pytest.mark.parametrize(("method", "path", "root", "sid"), [
    ("POST", "/sessions/abc/samples", "", "abc"),
    ("POST", "/api/sessions/abc/samples", "/api", "abc"),
    ("GET", "/sessions/abc/samples", "", None),
    ("POST", "/sessions//samples", "", None),
    ("POST", "/sessions/a/b/samples", "", None),
    ("POST", "/sessions/abc", "", None),
    ("POST", "/sessions", "", None),
])
def test_only_the_samples_endpoint_takes_the_fast_path(method, path, root, sid):
    scope = {"type": "http", "method": method, "path": path, "root_path": root}
    assert _session_id(scope) == sid


@pytest.mark.parametrize(("raw", "want"), [(None, False), ("true", True), ("1", True),
                                           ("off", False), ("0", False)])
def test_otel_is_off_unless_asked_for(monkeypatch, raw, want):
    from service.settings import otel_from_env

    if raw is None:
        monkeypatch.delenv("EVAP_OTEL", raising=False)
    else:
        monkeypatch.setenv("EVAP_OTEL", raw)
    assert otel_from_env() is want
    assert Settings().otel is want  # the same value as the settings field reads


def test_otel_setting_that_is_not_a_boolean_is_refused(monkeypatch):
    from pydantic import ValidationError

    from service.settings import otel_from_env

    monkeypatch.setenv("EVAP_OTEL", "maybe")
    with pytest.raises(ValidationError):
        otel_from_env()
