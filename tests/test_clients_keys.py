"""The clients against a service with access keys: ``EvapClient(api_key=...)`` and
``EVAP_API_KEY``, the typed 401/403 exceptions and what they say, replay over HTTP with the
key from the environment."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import ROOT, experiments

from clients import client as cl
from service.access.keyfile import Role, add_key


@pytest.fixture(scope="module")
def keyed(serve, tmp_path_factory):
    path = tmp_path_factory.mktemp("keys") / "keys.txt"
    keys = {"writer": add_key(path, "acme", Role.writer),
            "reader": add_key(path, "acme", Role.reader)}
    return serve(EVAP_ZENOH="off", EVAP_API_KEYS=str(path)), keys


def test_api_key_argument_and_environment(keyed, monkeypatch):
    server, keys = keyed
    with cl.EvapClient(server.url, api_key=keys["writer"]) as c:
        sid = c.create("ekf", session_id="k1")["session_id"]
        assert sid == "acme.k1" and c.post(sid, [191.7, 215.9], [49.7])["k"] == 0
    monkeypatch.setenv("EVAP_API_KEY", keys["reader"])
    with cl.EvapClient(server.url) as c:
        assert c.sessions() == ["acme.k1"] and c.get(sid)["k"] == 0
        with pytest.raises(cl.PermissionDeniedError) as e:
            c.post(sid, [191.7, 215.9], [49.7])
        assert e.value.status == 403 and "writer" in str(e.value)
    monkeypatch.delenv("EVAP_API_KEY")
    with cl.EvapClient(server.url) as c, pytest.raises(cl.AuthenticationError) as e:
        c.sessions()
    assert e.value.status == 401 and "EVAP_API_KEY" in str(e.value)
    assert "python -m service.keys" in str(e.value)
    with cl.EvapClient(server.url, api_key="evap_not-a-key") as c, \
            pytest.raises(cl.AuthenticationError) as e:
        c.delete(sid)
    assert "unknown or revoked key" in str(e.value)
    with cl.EvapClient(server.url, api_key=keys["writer"]) as c:
        c.delete(sid)


def test_replay_takes_the_key_from_the_environment(keyed, tmp_path):
    from training.io import save_experiments

    server, keys = keyed
    path = tmp_path / "set.npz"
    save_experiments(path, experiments(1, 20, seed=13))
    cmd = [sys.executable, "-m", "clients.replay", "--test-set", str(path), "--url", server.url,
           "--backend", "ekf", "--every", "20"]
    env = {k: v for k, v in os.environ.items() if k != "EVAP_API_KEY"}
    refused = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120,
                             env=env)
    assert refused.returncode != 0 and "EVAP_API_KEY" in refused.stderr
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env={**env, "EVAP_API_KEY": keys["writer"]})
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["samples"] == 20 and summary["session_id"].startswith("acme.replay-")
