"""The meta-filter's bfloat16 KV cache (``EVAP_KV_CACHE=bfloat16``): what it stores, how far
its estimates are from ``forward``, and the service running on it."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
import torch
from conftest import CACHE_V1
from tolerances import assert_float32_close

from filters.meta import MetaFilter, MetaFilterEngine
from training.export import export_untrained
from training.simulate import sample_instances


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return export_untrained(tmp_path_factory.mktemp("m") / "tiny.pt", preset="tiny", seed=3)


@pytest.fixture(scope="module")
def stream():
    """Raw (u1, u2, y) of one instance, 300 samples: several rebuilds at n_ctx = 64."""
    d = sample_instances(1, 300, torch.Generator().manual_seed(11))
    return torch.cat([d["u"], d["y"]], dim=-1).numpy()[0]


def test_the_cache_holds_the_float32_keys_and_values_rounded(model_path, stream):
    exact, half = MetaFilterEngine(model_path), MetaFilterEngine(model_path, kv_bf16=True)
    assert exact.cache.dtype == torch.float32 and half.cache.dtype == torch.bfloat16
    a, b = exact.open(), half.open()
    exact.restore([a], stream[None, :50])
    half.restore([b], stream[None, :50])
    kv_a = exact.cache[:, :, a.slot, :, :50]
    kv_b = half.cache[:, :, b.slot, :, :50]
    assert torch.equal(kv_b, kv_a.to(torch.bfloat16))
    assert not torch.equal(kv_b.float(), kv_a)  # the rounding is real: the test can fail


def test_estimates_stay_within_a_hundredth_of_a_class_std_of_forward(model_path, stream):
    """Streamed across rebuilds, the bfloat16 cache's estimates against the float32 cache's
    (equal to ``forward`` on the window, tests/test_meta_stream.py)."""
    exact, half = MetaFilterEngine(model_path), MetaFilterEngine(model_path, kv_bf16=True)
    a, b = MetaFilter(exact), MetaFilter(half)
    diff = np.array([np.abs(a.step(w[:2], w[2:]).x_hat - b.step(w[:2], w[2:]).x_hat)
                     for w in stream])
    x_std = np.array(exact.meta["normalisation"]["x_std"])
    assert (diff.max(axis=0) <= 0.01 * x_std).all(), diff.max(axis=0)
    assert diff.max() > 1e-5  # not silently float32


def test_a_file_exported_before_the_option_says_how_to_get_it():
    with pytest.raises(ValueError, match="export it again"):
        MetaFilterEngine(CACHE_V1, kv_bf16=True)
    assert MetaFilterEngine(CACHE_V1).cache.dtype == torch.float32  # still serves float32


def test_the_service_steps_sessions_on_the_bfloat16_cache(serve, model_path, stream):
    server = serve(EVAP_MODEL=str(model_path), EVAP_DEFAULT_BACKEND="meta_filter",
                   EVAP_ZENOH="off", EVAP_KV_CACHE="bfloat16")
    half = MetaFilter(MetaFilterEngine(model_path, max_streams=1, kv_bf16=True))
    exact = MetaFilter(MetaFilterEngine(model_path, max_streams=1))
    T = 100  # past n_ctx = 64: one rebuild
    with httpx.Client(base_url=server.url, timeout=30.0) as http:
        ready = http.get("/readyz").json()
        assert ready["model"]["kv_cache"] == "bfloat16"
        sid = http.post("/sessions", json={}).json()["session_id"]
        r = http.post(f"/sessions/{sid}/samples", json={"samples": [
            {"u": w[:2].tolist(), "y": w[2:].tolist()} for w in stream[:T]]})
        assert r.status_code == 200, r.text
        got = np.array([e["x_hat"] for e in r.json()["estimates"]])
    want = np.array([half.step(w[:2], w[2:]).x_hat for w in stream[:T]])
    assert_float32_close(got, want)
    fp32 = np.array([exact.step(w[:2], w[2:]).x_hat for w in stream[:T]])
    assert np.abs(got - fp32).max() > 1e-5  # the setting took effect
