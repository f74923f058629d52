"""The meta_filter backend through the service (a tiny untrained model exported to a temp
file): estimates equal each stream stepped alone in the engine, across the re-anchoring at
n_ctx, while the micro-batcher steps many sessions in one model call."""

from __future__ import annotations

import asyncio
import json

import httpx
import numpy as np
import pytest
import zenoh
from conftest import experiments, sample_publisher, wait_for, zenoh_config
from tolerances import assert_float32_close


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    from training.export import export_untrained

    return export_untrained(tmp_path_factory.mktemp("model") / "tiny.pt", preset="tiny")


@pytest.fixture(scope="module")
def meta_server(serve, model_path):
    return serve(EVAP_MODEL=str(model_path), EVAP_DEFAULT_BACKEND="meta_filter",
                 EVAP_ZENOH="on", EVAP_MICROBATCH_MS="5")


def alone(model_path, u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x_hat, x_std (T, 2) of one stream stepped alone in its own engine (no service)."""
    from filters.meta import MetaFilter, MetaFilterEngine

    f = MetaFilter(MetaFilterEngine(model_path, max_streams=1))
    est = [f.step(uk, yk) for uk, yk in zip(u, y, strict=True)]
    return np.array([e.x_hat for e in est]), np.array([e.x_std for e in est])


def test_create_and_ready(meta_server):
    with httpx.Client(base_url=meta_server.url) as http:
        r = http.post("/sessions", json={})  # the default backend
        assert r.status_code == 201
        body = r.json()
        assert body["backend"] == "meta_filter" and body["params"] is None
        assert body["n_ctx"] == 64 and body["k"] == -1
        r = http.post("/sessions", json={"backend": "meta_filter", "params": {"UA2": 7.0}})
        assert r.status_code == 422 and r.json()["error"] == "invalid_params"
        ready = http.get("/readyz")
        assert ready.status_code == 200 and ready.json()["model"]["loaded"] is True
        assert ready.json()["zenoh"]["up"] is True


async def _post_all(url: str, data: dict, T: int) -> list[list[dict]]:
    async with httpx.AsyncClient(base_url=url, timeout=60.0) as client:
        async def one(i: int) -> list[dict]:
            sid = (await client.post("/sessions", json={"backend": "meta_filter"})).json()[
                "session_id"]
            out = []
            for k in range(T):
                r = await client.post(f"/sessions/{sid}/samples", json={
                    "u": data["u"][i, k].tolist(), "y": data["y"][i, k].tolist()})
                out.append(r.json())
            return out
        return await asyncio.gather(*(one(i) for i in range(len(data["u"]))))


def test_concurrent_sessions_equal_streams_alone_past_n_ctx(meta_server, model_path):
    T = 80  # > n_ctx = 64: the window re-anchors at k = 64
    data = experiments(6, T, seed=21)
    results = asyncio.run(_post_all(meta_server.url, data, T))
    for i, got in enumerate(results):
        assert [g["k"] for g in got] == list(range(T))
        ref_x, ref_std = alone(model_path, data["u"][i], data["y"][i])
        assert_float32_close([g["x_hat"] for g in got], ref_x)
        assert_float32_close([g["x_std"] for g in got], ref_std)


def _histogram(text: str, name: str, backend: str) -> tuple[float, float]:
    vals = {}
    for suffix in ("sum", "count"):
        key = f'{name}_{suffix}{{backend="{backend}"}} '
        vals[suffix] = next(float(line.split()[-1]) for line in text.splitlines()
                            if line.startswith(key))
    return vals["sum"], vals["count"]


def test_zenoh_samples_of_many_sessions_share_model_calls(meta_server, model_path):
    n, T = 16, 30
    data = experiments(n, T, seed=22)
    got: dict[str, list] = {f"zm-{i}": [] for i in range(n)}
    with httpx.Client(base_url=meta_server.url) as http, \
            zenoh.open(zenoh_config([meta_server.zenoh_endpoint])) as z:
        sub = z.declare_subscriber(
            "evap/*/x_hat",
            lambda s: got.get(str(s.key_expr).split("/")[1], []).append(
                json.loads(s.payload.to_bytes())))
        pubs = [sample_publisher(z, f"evap/zm-{i}/samples") for i in range(n)]
        wait_for(lambda: all(p.matching_status.matching for p in pubs), what="matching")
        # The service must know our subscriber before the samples (probe: one sample first).
        pubs[0].put(json.dumps({"u": data["u"][0, 0].tolist(), "y": data["y"][0, 0].tolist()}))
        wait_for(lambda: len(got["zm-0"]) == 1, timeout=30.0, what="the probe's estimate")
        m0 = http.get("/metrics").text
        for k in range(T):  # round robin: samples of 16 sessions arrive together
            for i in range(n):
                if i == 0 and k == 0:
                    continue
                pubs[i].put(json.dumps({"u": data["u"][i, k].tolist(),
                                        "y": data["y"][i, k].tolist()}))
        wait_for(lambda: all(len(v) == T for v in got.values()), timeout=60.0,
                 what="all estimates")
        m1 = http.get("/metrics").text
        sub.undeclare()
    for i in range(n):
        msgs = got[f"zm-{i}"]
        assert [m["k"] for m in msgs] == list(range(T))
        ref_x, _ = alone(model_path, data["u"][i], data["y"][i])
        assert_float32_close([m["x_hat"] for m in msgs], ref_x)
    s0, c0 = _histogram(m0, "evap_batch_size", "meta_filter")
    s1, c1 = _histogram(m1, "evap_batch_size", "meta_filter")
    assert s1 - s0 == n * T - 1  # every sample stepped once
    assert (s1 - s0) / (c1 - c0) > 2  # ... in calls of several sessions on average


async def _delete_during_batch(url: str, data: dict) -> tuple:
    async with httpx.AsyncClient(base_url=url, timeout=60.0) as client:
        a, b = [(await client.post("/sessions", json={"backend": "meta_filter"})).json()[
            "session_id"] for _ in range(2)]

        def batch(i: int) -> dict:
            return {"samples": [{"u": uk.tolist(), "y": yk.tolist()}
                                for uk, yk in zip(data["u"][i], data["y"][i], strict=True)]}

        ra, rb, rd = await asyncio.gather(client.post(f"/sessions/{a}/samples", json=batch(0)),
                                          client.post(f"/sessions/{b}/samples", json=batch(1)),
                                          client.delete(f"/sessions/{a}"))
        return ra, rb, rd, (await client.get(f"/sessions/{a}")).status_code


def test_delete_during_a_batch_spares_the_other_sessions(meta_server, model_path):
    data = experiments(2, 60, seed=23)  # 60 samples: several rounds of 16 per session
    ra, rb, rd, after = asyncio.run(_delete_during_batch(meta_server.url, data))
    assert rd.status_code == 204 and after == 404
    assert ra.status_code in (200, 404)  # finished before the delete, or cut by it
    if ra.status_code == 404:
        assert ra.json()["error"] == "unknown_session"
    assert rb.status_code == 200
    ref_x, _ = alone(model_path, data["u"][1], data["y"][1])
    assert_float32_close([e["x_hat"] for e in rb.json()["estimates"]], ref_x)
    assert "Traceback" not in meta_server.log()
