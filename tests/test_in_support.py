"""``in_support`` on a real service with tiny untrained models: every ``meta_filter`` estimate
says whether its input lay in the model's input support (from the model's ``meta.json``, else
u_s +/- 20), over REST, the event stream and Zenoh; the samples outside are counted in the
session's info and in /metrics; EKF estimates carry no such flag. The range read from a model
file with its own ``input_support`` is checked on the service's backend in this process (one
server fewer to start)."""

from __future__ import annotations

import json
import math

import httpx
import numpy as np
import pytest
import torch
from conftest import messages_on, metric, zenoh_peer
from sse_client import SSEReader

from filters.support import read_input_support
from plants import evaporator as plant

U_S = np.array(plant.U_S)
CUSTOM = {"u_low": [150.0, 150.0], "u_high": [250.0, 260.0]}  # wider than u_s +/- 20
OUTSIDE = 'evap_outside_support_total{backend="%s"}'


def with_meta(src, dst, support):
    """A copy of the TorchScript file ``src`` whose meta.json has ``input_support = support``
    (None: no such key, as in the models exported before it existed)."""
    extra = {"meta.json": ""}
    model = torch.jit.load(str(src), map_location="cpu", _extra_files=extra)
    meta = json.loads(extra["meta.json"])
    meta.pop("input_support", None)
    if support is not None:
        meta["input_support"] = support
    torch.jit.save(model, str(dst), _extra_files={"meta.json": json.dumps(meta)})
    return dst


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    from training.export import export_untrained

    d = tmp_path_factory.mktemp("models")
    tiny = export_untrained(d / "tiny.pt", preset="tiny")
    return {"fallback": with_meta(tiny, d / "fallback.pt", None),
            "custom": with_meta(tiny, d / "custom.pt", CUSTOM),
            "broken": with_meta(tiny, d / "broken.pt", {"u_low": [150.0], "u_high": [1, 2]})}


@pytest.fixture(scope="module")
def fallback_server(serve, models):
    return serve(EVAP_MODEL=str(models["fallback"]), EVAP_ZENOH="on",
                 EVAP_DEFAULT_BACKEND="meta_filter")


def inside(U: np.ndarray, low, high) -> list[bool]:
    """The expected flags: every channel within [low, high]."""
    return [all(lo <= u <= hi for u, lo, hi in zip(row, low, high, strict=True)) for row in U]


def test_read_input_support_from_meta_or_the_spec_band():
    default = read_input_support({"n_ctx": 64})
    assert default.source == "default"
    assert default.u_low.tolist() == [u - 20 for u in plant.U_S]
    assert default.u_high.tolist() == [u + 20 for u in plant.U_S]
    own = read_input_support({"input_support": CUSTOM})
    assert own.source == "model" and own.as_dict() == {**CUSTOM, "source": "model"}
    for bad in ([1, 2], {"u_low": [1.0, 2.0]}, {"u_low": [1.0], "u_high": [2.0, 3.0]},
                {"u_low": ["1", 2.0], "u_high": [2.0, 3.0]},
                {"u_low": [True, 2.0], "u_high": [2.0, 3.0]},
                {"u_low": [math.nan, 2.0], "u_high": [2.0, 3.0]},
                {"u_low": [5.0, 2.0], "u_high": [4.0, 3.0]}):
        with pytest.raises(ValueError, match="input_support"):
            read_input_support({"input_support": bad})


def meta_backend(model):
    """The service's meta_filter backend on ``model``, in this process (not loaded yet)."""
    from plants import registry
    from service.core.backends import MetaBackend
    from service.core.metrics import Metrics
    from service.settings import Settings

    return MetaBackend(Settings(model=model, zenoh=False), Metrics(),
                       registry.builtin("evaporator"), model)


def test_a_model_with_a_malformed_support_does_not_load(models):
    backend = meta_backend(models["broken"])
    try:
        with pytest.raises(ValueError, match="input_support.u_low must be 2 finite numbers"):
            backend.load()
    finally:
        backend.shutdown()


def test_the_support_is_read_from_the_model_file(models):
    U = np.array([U_S + 30,  # outside u_s +/- 20, inside this model's support
                  [140.0, 215.0], [250.0, 260.0], [250.0, 261.0]])
    expected = inside(U, CUSTOM["u_low"], CUSTOM["u_high"])
    assert expected == [True, False, True, False]
    backend = meta_backend(models["custom"])
    try:
        backend.load()
        assert backend.input_support.as_dict() == {**CUSTOM, "source": "model"}
        streams = [backend.open(None) for _ in U]
        est = backend.step_many(streams, U, np.full((len(U), 1), 49.7))
    finally:
        backend.shutdown()
    assert [e.in_support for e in est] == expected


def test_inside_and_outside_the_default_band_flagged_counted(fallback_server):
    low, high = U_S - 20, U_S + 20
    U = np.array([U_S + [10, -10],  # inside
                  U_S + 30,  # outside, both channels
                  high,  # on the bounds: inside (inclusive)
                  [np.nextafter(high[0], np.inf), high[1]],  # just past one bound
                  low,
                  U_S + [0, -25]])  # one channel outside
    expected = inside(U, low, high)
    assert expected == [True, False, True, False, True, False]
    with httpx.Client(base_url=fallback_server.url, timeout=30.0) as http:
        m0 = http.get("/metrics").text
        sid = http.post("/sessions", json={"backend": "meta_filter"}).json()["session_id"]
        one = http.post(f"/sessions/{sid}/samples", json={"u": U[0].tolist(), "y": [49.7]}).json()
        assert one["in_support"] is True
        batch = http.post(f"/sessions/{sid}/samples", json={"samples": [
            {"u": u.tolist(), "y": [49.7]} for u in U[1:]]}).json()["estimates"]
        assert [e["in_support"] for e in batch] == expected[1:]
        info = http.get(f"/sessions/{sid}").json()
        m1 = http.get("/metrics").text
    assert info["estimate"]["in_support"] is False  # the last sample's
    assert info["n_outside_support"] == expected.count(False) == 3
    assert info["input_support"] == {"u_low": low.tolist(), "u_high": high.tolist(),
                                     "source": "default"}
    assert metric(m1, OUTSIDE % "meta_filter") - metric(m0, OUTSIDE % "meta_filter") == 3


def test_ekf_estimates_carry_no_flag(fallback_server):
    with httpx.Client(base_url=fallback_server.url, timeout=30.0) as http:
        m0 = http.get("/metrics").text
        sid = http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
        one = http.post(f"/sessions/{sid}/samples", json={"u": (U_S + 30).tolist(),
                                                          "y": [49.7]}).json()
        batch = http.post(f"/sessions/{sid}/samples", json={"samples": [
            {"u": (U_S + 30).tolist(), "y": [49.7]}]}).json()["estimates"]
        info = http.get(f"/sessions/{sid}").json()
        m1 = http.get("/metrics").text
    assert set(one) == {"k", "x_hat", "x_std"} and set(batch[0]) == {"k", "x_hat", "x_std"}
    assert "in_support" not in info["estimate"]
    assert "n_outside_support" not in info and "input_support" not in info
    assert metric(m1, OUTSIDE % "ekf") == metric(m0, OUTSIDE % "ekf") == 0


def test_the_flag_on_the_event_stream_and_zenoh(fallback_server):
    sid = "support-streams"
    U = np.array([U_S + 5, U_S + 30, U_S - 5])
    with httpx.Client(base_url=fallback_server.url, timeout=30.0) as http, \
            zenoh_peer(fallback_server) as (_, inbox):
        http.post("/sessions", json={"backend": "meta_filter", "session_id": sid})
        reader = SSEReader(f"{fallback_server.url}/sessions/{sid}/events")
        http.post(f"/sessions/{sid}/samples",
                  json={"samples": [{"u": u.tolist(), "y": [49.7]} for u in U]})
        events = [e.data for e in reader.take(3)]
        published = messages_on(inbox, f"evap/{sid}/x_hat", 3)
        reader.close()
    assert [e["in_support"] for e in events] == [True, False, True]
    assert published == events
