"""The README's quick start, run as a newcomer would: its curl lines (with the real curl) and
its Python snippet against a live service with the shipped model, and the answers the README
states for them."""

from __future__ import annotations

import contextlib
import io
import json
import re
import shlex
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import experiments

from service.settings import DEFAULT_MODEL

README = (Path(__file__).resolve().parent.parent / "README.md").read_text()
U_S = np.array([191.713, 215.888])


def block(heading: str, lang: str) -> str:
    """The first ```lang block after ``heading``."""
    after = README[README.index(heading):]
    m = re.search(rf"```{lang}\n(.*?)```", after, re.S)
    assert m, f"no {lang} block under {heading!r}"
    return m.group(1)


@pytest.fixture(scope="module")
def server(serve):
    return serve(EVAP_MODEL=str(DEFAULT_MODEL), EVAP_DEFAULT_BACKEND="meta_filter",
                 EVAP_ZENOH="off")


def curl(line: str, url: str) -> tuple[int, object]:
    args = shlex.split(line.replace("localhost:8000", url.removeprefix("http://")),
                       comments=True)
    assert args[0] == "curl"
    out = subprocess.run([*args, "-w", "\n%{http_code}"], capture_output=True, text=True,
                         check=True, timeout=60).stdout
    body, status = out.rsplit("\n", 1)
    return int(status), json.loads(body)


def numbers(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


def test_the_three_curl_lines_answer_what_the_readme_says(server):
    lines = [ln for ln in block("### Three lines of curl", "bash").splitlines() if ln.strip()]
    assert len(lines) == 3
    status, created = curl(lines[0], server.url)
    said = re.search(r"The first answers `(\d+) (\{.*?\})`", README)
    assert status == int(said.group(1)) and created == json.loads(said.group(2))

    status, est = curl(lines[1], server.url)
    shape = json.loads(re.sub(r"\[[^\]]*\]", "[0, 0]",
                              re.search(r"the second `(\{.*?\})`", README).group(1)))
    assert status == 200 and set(est) == set(shape) and est["k"] == shape["k"] == 0
    assert est["in_support"] is shape["in_support"] is True
    x_hat = re.search(r"`x_hat = \[([^\]]*)\]`", README).group(1)
    x_std = re.search(r"`x_std = \[([^\]]*)\]`", README).group(1)
    np.testing.assert_allclose(est["x_hat"], numbers(x_hat), atol=0.005 + 1e-6, rtol=0)
    np.testing.assert_allclose(est["x_std"], numbers(x_std), atol=0.005 + 1e-6, rtol=0)

    status, info = curl(lines[2], server.url)
    assert status == 200 and info["k"] == 0 and info["estimate"]["x_hat"] == est["x_hat"]


def test_an_input_outside_the_training_range_is_flagged_as_the_readme_says(server):
    """"... false when the sample's input lies outside that range (`u = u_s + 30`, say)"."""
    assert "`u = u_s + 30`" in README and "`u_s +/- 20`" in README
    import httpx

    with httpx.Client(base_url=server.url, timeout=30.0) as http:
        sid = http.post("/sessions", json={"backend": "meta_filter"}).json()["session_id"]
        inside = http.post(f"/sessions/{sid}/samples",
                           json={"u": (U_S + 20).tolist(), "y": [49.743]}).json()
        outside = http.post(f"/sessions/{sid}/samples",
                            json={"u": (U_S + 30).tolist(), "y": [49.743]}).json()
    assert inside["in_support"] is True and outside["in_support"] is False


def test_the_python_snippet_runs_as_written(server):
    code = block("### From Python", "python").replace("http://127.0.0.1:8000", server.url)
    data = experiments(1, 7, seed=4)
    U, Y = data["u"][0], data["y"][0]
    scope = {"U": U, "Y": Y}
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(code, "README.md (From Python)", "exec"), scope)  # noqa: S102
    assert scope["est"]["k"] == 0 and len(scope["est"]["x_hat"]) == 2
    assert [e["k"] for e in scope["many"]] == list(range(1, 1 + len(U)))
    last = json.loads(printed.getvalue().replace("'", '"').replace("True", "true"))
    assert last["k"] == len(U) and last["x_hat"] == scope["many"][-1]["x_hat"]


def test_every_page_the_readme_links_exists_and_every_setting_is_documented():
    root = Path(__file__).resolve().parent.parent
    links = re.findall(r"\]\((docs/[^)#]+)", README)
    assert links and all((root / link).is_file() for link in links), links
    from service.settings import Settings

    docs = README + "".join(p.read_text() for p in (root / "docs").glob("*.md"))
    undocumented = [f"EVAP_{name.upper()}" for name in Settings.model_fields
                    if f"EVAP_{name.upper()}" not in docs]
    assert not undocumented, f"settings no page names: {undocumented}"
