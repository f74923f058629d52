"""docs/custom-plant.md, done: a class nobody built in, from a blank file to a served estimate.

In a temporary directory: write the plant-class file of the walk-through (two tanks in series,
the lower level measured), check it, simulate a test set, train a tiny meta-filter for a few
seconds, evaluate it beside the oracle EKF, serve the class beside the evaporator on a real
uvicorn and stream the test set's first instance through REST. Each step runs the command a
user runs (``python -m ...``) in a subprocess; the served estimates are compared with the
project's filters run here on the same samples.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import httpx
import numpy as np
from conftest import ROOT, start_server

# The file of docs/custom-plant.md, as a user would save it (the test reads it from the page
# itself, so the page cannot drift from what works).
DOC = ROOT / "docs" / "custom-plant.md"


def class_file_of_the_doc() -> str:
    text = DOC.read_text()
    start = text.index("```python\n# two_tanks.py") + len("```python\n")
    return textwrap.dedent(text[start:text.index("```", start)])


def run(*args: str, cwd: Path) -> str:
    proc = subprocess.run([sys.executable, "-m", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=900,
                          env={"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1",
                               "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, f"{args}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout + proc.stderr


def test_a_class_of_ones_own_from_a_blank_file_to_a_served_estimate(tmp_path):
    from filters.ekf import EKF
    from plants import registry
    from training.evaluate import Options, _meta_filter, run_backend

    plant_file = tmp_path / "two_tanks.py"
    plant_file.write_text(class_file_of_the_doc())
    f = str(plant_file)

    checked = run("plants", "check", f, cwd=tmp_path)
    assert "usable" in checked and "not usable" not in checked

    run("training.dataset", "--plant", f, "--n", "4", "--seed", "7", "--inputs", "prbs",
        "--out", "test.npz", cwd=tmp_path)
    run("training.train", "--plant", f, "--preset", "tiny", "--iters", "30", "--batch-size",
        "8", "--val-size", "8", "--val-every", "30", "--pool-size", "16", "--no-progress",
        "--seed", "3", "--out", "run", "--export", "two_tanks.pt", cwd=tmp_path)
    model = tmp_path / "two_tanks.pt"
    assert model.is_file()
    run("training.evaluate", "--plant", f, "--test-set", "test.npz", "--model", str(model),
        "--backends", "meta_filter,ekf_oracle", "--out", "eval", cwd=tmp_path)
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert {"meta_filter", "ekf_oracle"} <= set(metrics["backends"])

    pc = registry.load(plant_file)
    data = dict(np.load(tmp_path / "test.npz"))
    assert str(data["plant"]) == "two_tanks" == pc.name
    u, y = data["u"][0], data["y"][0]
    server = start_server(tmp_path, EVAP_ZENOH="off", EVAP_PLANTS=f"evaporator,{f}",
                          EVAP_MODELS=f"two_tanks={model}")
    try:
        with httpx.Client(base_url=server.url, timeout=60) as c:
            listed = {p["name"]: p for p in c.get("/plants").json()["plants"]}
            assert sorted(listed["two_tanks"]["backends"]) == ["ekf", "ekf_augmented",
                                                               "meta_filter"]
            assert [s["name"] for s in listed["two_tanks"]["states"]] == ["h1", "h2"]
            meta = c.post("/sessions", json={"plant": "two_tanks", "backend": "meta_filter"})
            assert meta.status_code == 201, meta.text
            ekf = c.post("/sessions", json={"plant": "two_tanks", "backend": "ekf", "params":
                                            dict(zip(pc.param_names, data["params"][0].tolist(),
                                                     strict=True))}).json()
            rows = [{"u": a.tolist(), "y": b.tolist()} for a, b in zip(u, y, strict=True)]
            got_meta = c.post(f"/sessions/{meta.json()['session_id']}/samples",
                              json={"samples": rows}).json()["estimates"]
            got_ekf = c.post(f"/sessions/{ekf['session_id']}/samples",
                             json={"samples": rows}).json()["estimates"]
            view = c.get("/dashboard/api/view",
                         params={"session_id": meta.json()["session_id"]}).json()
    finally:
        server.stop()
    one = {k: data[k][:1] for k in ("u", "y", "x", "params")}
    want = run_backend("meta_filter", lambda p: _meta_filter(p, Options(model, plant=pc)), one,
                       progress=False)
    np.testing.assert_allclose([e["x_hat"] for e in got_meta], want.x_hat[0], atol=1e-4, rtol=0)
    oracle = EKF(data["params"][0], plant=pc, engine="filterpy")
    np.testing.assert_allclose([e["x_hat"] for e in got_ekf],
                               [oracle.step(a, b).x_hat for a, b in zip(u, y, strict=True)],
                               rtol=1e-9, atol=1e-9)
    assert view["session"]["plant"] == "two_tanks"
    assert len(view["history"]["x_hat"][0]) == 2 and len(view["history"]["u"][0]) == 1
