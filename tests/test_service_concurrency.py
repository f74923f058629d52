"""Through the service, each EKF backend gives exactly the estimates of the evaluation
harness on the same experiment; 64 sessions posting concurrently lose and reorder nothing.

The concurrent test posts each session's 200 samples in requests of 1 to 12 samples rather
than one by one: the ordering and loss it checks are the same (every request of every session
is in flight with the others), and it runs in tens of seconds on 2 shared cores instead of
minutes (an httpx client does a few hundred requests/s at best; throughput is measured by
``benchmarks/load.py`` with wrk)."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest
from conftest import experiments, reference_estimates


def _samples(u: np.ndarray, y: np.ndarray) -> list[dict]:
    return [{"u": uk.tolist(), "y": yk.tolist()} for uk, yk in zip(u, y, strict=True)]


@pytest.mark.parametrize(("backend", "with_params"), [
    ("ekf", True),  # O-EKF: the instance's true parameters
    ("ekf", False),  # N-EKF: nominal parameters
    ("ekf_augmented", True),  # E-EKF: UA2 estimated, the others given
])
def test_service_equals_direct_filter(ekf_server, backend, with_params):
    data = experiments(2, 120, seed=11)
    with httpx.Client(base_url=ekf_server.url, timeout=30.0) as http:
        for i in range(2):
            p = data["params"][i]
            body = {"backend": backend}
            if with_params:
                body["params"] = dict(zip(
                    http.post("/sessions", json={"backend": "ekf"}).json()["params"],
                    p.tolist(), strict=True))
            sid = http.post("/sessions", json=body).json()["session_id"]
            samples = _samples(data["u"][i], data["y"][i])
            got = [http.post(f"/sessions/{sid}/samples", json=s).json() for s in samples[:20]]
            for start in range(20, 120, 50):  # the rest in batches
                r = http.post(f"/sessions/{sid}/samples",
                              json={"samples": samples[start:start + 50]})
                got += r.json()["estimates"]
            ref_x, ref_std = reference_estimates(backend, p if with_params else None,
                                                 data["u"][i], data["y"][i])
            assert [g["k"] for g in got] == list(range(120))
            np.testing.assert_allclose([g["x_hat"] for g in got], ref_x, rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose([g["x_std"] for g in got], ref_std, rtol=1e-12, atol=1e-9)


N_SESSIONS, T = 64, 200


async def _stream(client: httpx.AsyncClient, backend: str, params: dict,
                  samples: list[dict], seed: int) -> tuple[str, list[dict]]:
    r = await client.post("/sessions", json={"backend": backend, "params": params})
    sid = r.json()["session_id"]
    out = []
    # Requests of 1 to 12 samples (seeded sizes; a size-1 request is the one-sample body),
    # each session's in order, all 64 sessions in flight together.
    sizes = np.random.default_rng(seed).integers(1, 13, T)
    start = 0
    for n in sizes:
        if start >= len(samples):
            break
        chunk = samples[start:start + n]
        start += len(chunk)
        body = chunk[0] if len(chunk) == 1 else {"samples": chunk}
        r = await client.post(f"/sessions/{sid}/samples", json=body)
        assert r.status_code == 200, r.text
        out += [r.json()] if len(chunk) == 1 else r.json()["estimates"]
    return sid, out


async def _all(url: str, data: dict, names: list[str]) -> list:
    limits = httpx.Limits(max_connections=N_SESSIONS, max_keepalive_connections=N_SESSIONS)
    async with httpx.AsyncClient(base_url=url, timeout=120.0, limits=limits) as client:
        jobs = [_stream(client, "ekf", dict(zip(names, data["params"][i].tolist(), strict=True)),
                        _samples(data["u"][i], data["y"][i]), seed=i) for i in range(N_SESSIONS)]
        results = await asyncio.gather(*jobs)
        infos = [(await client.get(f"/sessions/{sid}")).json() for sid, _ in results]
    return list(zip(results, infos, strict=True))


def test_64_sessions_concurrently_nothing_lost_or_reordered(ekf_server):
    from plants import evaporator as plant

    data = experiments(N_SESSIONS, T, seed=5)
    results = asyncio.run(_all(ekf_server.url, data, list(plant.PARAM_NAMES)))
    for i, ((_, got), info) in enumerate(results):
        assert [g["k"] for g in got] == list(range(T)), f"session {i}"
        assert info["k"] == T - 1 and info["pending"] == 0
        ref_x, _ = reference_estimates("ekf", data["params"][i], data["u"][i], data["y"][i])
        np.testing.assert_allclose([g["x_hat"] for g in got], ref_x, rtol=1e-12, atol=1e-9,
                                   err_msg=f"session {i}")
