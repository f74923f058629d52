"""The OpenAPI document tells the truth: schemathesis against a live uvicorn finds nothing.

Checks: no 5xx (``not_a_server_error``), data outside the schema is refused with a 4xx
(``negative_data_rejection``), every response matches the schema declared for its status
(``response_schema_conformance``: errors included, ``{"error", "detail"}``). Every JSON
operation of the document is tested; streams (``text/event-stream``) and HTML pages are left
out (a stream never ends, a page has no schema). The number of examples is bounded and the
generation seeded, so a run is reproducible and takes seconds.
"""

from __future__ import annotations

import subprocess
import sys

import httpx
import pytest

from training.export import export_untrained

CHECKS = "not_a_server_error,negative_data_rejection,response_schema_conformance"
NOT_JSON = ("text/event-stream", "text/html")


@pytest.fixture(scope="module")
def server(serve, tmp_path_factory):
    # A tiny model, so that meta_filter sessions open (no 503 model_not_loaded to report).
    model = export_untrained(tmp_path_factory.mktemp("m") / "tiny.pt", preset="tiny", seed=0)
    return serve(EVAP_ZENOH="off", EVAP_MODEL=str(model), EVAP_DEFAULT_BACKEND="ekf",
                 EVAP_MAX_SESSIONS="4096")


def streamed_or_html(document: dict) -> list[tuple[str, str]]:
    """(method, path) of the operations whose responses are not JSON documents."""
    out = []
    for path, ops in document["paths"].items():
        for method, op in ops.items():
            types = {t for r in op.get("responses", {}).values() for t in r.get("content", {})}
            if types & set(NOT_JSON):
                out.append((method.upper(), path))
    return out


def test_document_declares_the_error_body_not_fastapis_default(server):
    doc = httpx.get(server.url + "/openapi.json").json()
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    create = doc["paths"]["/sessions"]["post"]["responses"]
    for status in ("400", "409", "422", "503"):
        schema = create[status]["content"]["application/json"]["schema"]
        assert schema == {"$ref": "#/components/schemas/ErrorOut"}, status
    # the reproduction: a body of the wrong type is a 422 in the declared shape
    r = httpx.post(server.url + "/sessions", json=[None, None])
    assert r.status_code == 422 and set(r.json()) == {"error", "detail"}


@pytest.mark.parametrize("seed", [1, 2])
def test_schemathesis_finds_nothing(server, seed, tmp_path):
    doc = httpx.get(server.url + "/openapi.json").json()
    skipped = streamed_or_html(doc)
    cmd = [sys.executable, "-m", "schemathesis.cli", "run", server.url + "/openapi.json",
           "--checks", CHECKS, "--max-examples", "60", "--seed", str(seed),
           "--generation-database", "none", "--workers", "1", "--no-color",
           "--request-timeout", "20"]
    for _, path in skipped:
        cmd += ["--exclude-path", path]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    assert "No issues found" in run.stdout
