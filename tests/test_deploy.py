"""The recipes of deploy/ agree with the service they run: every EVAP_ variable they set is a
setting (and a replica's set passes the service's own checks), the replica ids are HAProxy's
server names, the router's command parses and its config builds, the state sits on the
image's volume or the unit's StateDirectory, and systemd accepts the unit."""

from __future__ import annotations

import configparser
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from test_docs_sources import NOT_SETTINGS
from test_image import IMAGE

from service.settings import Settings

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
HAPROXY_VARS = set(re.findall(r"presetenv (EVAP_\w+)", (DEPLOY / "haproxy.cfg").read_text()))
SETTINGS = {f"EVAP_{name.upper()}" for name in Settings.model_fields} | NOT_SETTINGS.keys()


def compose(name: str) -> dict:
    return yaml.safe_load((DEPLOY / name).read_text())["services"]


def _settings_of(env: dict[str, str], monkeypatch) -> Settings:
    for var in [v for v in os.environ if v.startswith("EVAP_")]:
        monkeypatch.delenv(var)
    for key, value in {**IMAGE.env, **env}.items():
        if key.startswith("EVAP_"):
            monkeypatch.setenv(key, str(value))
    return Settings()


def test_the_one_process_compose_file_keeps_the_state_on_the_images_volume(monkeypatch):
    svc = compose("compose.yaml")["evap"]
    assert f"evap-state:{IMAGE.volumes[0]}" in svc["volumes"]
    assert all(p.startswith("127.0.0.1:") for p in svc["ports"])  # the host's loopback only
    assert set(svc["environment"]) <= SETTINGS
    keys = Path(svc["environment"]["EVAP_API_KEYS"])
    assert any(v.endswith(f":{keys.parent}:ro") for v in svc["volumes"])
    s = _settings_of(svc["environment"], monkeypatch)
    assert s.state == f"sqlite:///{IMAGE.volumes[0]}/state.sqlite"


def test_the_cluster_compose_file_runs_replicas_the_service_accepts(monkeypatch):
    from service.router import parse_args
    from service.zenoh.config import router_config

    services = compose("compose.cluster.yaml")
    replicas = {n: s for n, s in services.items() if "EVAP_REPLICA_ID" in s.get("environment", {})}
    servers = re.findall(r"^\s*server (\w+) ", (DEPLOY / "haproxy.cfg").read_text(), re.M)
    assert sorted(s["environment"]["EVAP_REPLICA_ID"] for s in replicas.values()) == servers
    assert sorted(replicas) == servers  # each server's address names its replica's service
    proxy = services["haproxy"]["environment"]
    assert set(proxy) <= HAPROXY_VARS
    assert sorted(v.split(":")[0] for k, v in proxy.items() if k.startswith("EVAP_REPLICA_")) \
        == servers
    router = services["router"]["command"]
    assert router[:3] == ["python", "-m", "service.router"]
    args = parse_args(router[3:])
    router_config([args.listen], args.config, allow_remote=args.allow_remote)  # builds
    for name, svc in replicas.items():
        env = svc["environment"]
        assert set(env) <= SETTINGS, name
        s = _settings_of(env, monkeypatch)  # the service's own checks of a replica's settings
        assert s.replica_id == name and s.state.startswith("redis://redis:")
        assert s.connect_endpoints == [f"tcp/router:{args.listen.rsplit(':', 1)[1]}"]


def test_the_systemd_unit_runs_the_images_command_with_its_state_in_its_state_directory(tmp_path):
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str
    text = (DEPLOY / "evap-metafilter.service").read_text()
    unit.read_string(text)
    service = unit["Service"]
    env = dict(shlex.split(e)[0].split("=", 1) for e in re.findall(r"^Environment=(.+)$", text,
                                                                    re.M))
    assert set(env) - {"OMP_NUM_THREADS"} <= SETTINGS
    assert env["EVAP_STATE"] == f"sqlite:////var/lib/{service['StateDirectory']}/state.sqlite"
    assert env["EVAP_JIT_CACHE"].startswith(f"/var/cache/{service['CacheDirectory']}/")
    cmd = shlex.split(service["ExecStart"])
    assert Path(cmd[0]).name == IMAGE.cmd[0] and cmd[1] == IMAGE.cmd[1]
    assert cmd[cmd.index("--host") + 1] == "127.0.0.1"
    assert "--timeout-graceful-shutdown" in cmd and service["ExecReload"].endswith("-HUP $MAINPID")
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed: the unit's syntax is not verified")
    # verify checks that ExecStart exists: point it at this environment's uvicorn
    local = Path(sys.executable).parent / "uvicorn"
    copy = tmp_path / "evap-metafilter.service"
    copy.write_text(text.replace(cmd[0], str(local)))
    done = subprocess.run([analyze, "verify", str(copy)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
