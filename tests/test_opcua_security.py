"""OPC UA security between the bridge (a real process) and a plant server that serves only
Basic256Sha256 and requires a user: certificates the test makes itself (clients.opcua.certs).

- Trusted both ways, right password: estimates flow, over the encrypted endpoint (the only one).
- An unknown bridge certificate is refused; both sides say which file to trust, and moving
  that file into the server's trust directory lets the same bridge in.
- A server certificate the map does not trust is refused before any session; the message
  names the saved file to trust.
- A wrong password, or a bridge without security, is refused.
- The service's access key (SPEC 7) goes with every request; without it the bridge says so.
"""

from __future__ import annotations

import asyncio
import shutil
import subprocess
import sys

import httpx
import pytest
from asyncua import Client
from conftest import ROOT, free_port, wait_for
from opcua_helpers import ThreadedPlant, bridge_table, drive, plant_table, session_k, start_bridge

from clients.opcua.certs import make_cert_pair
from clients.opcua.mapfile import DEFAULT_APPLICATION_URI

PASSWORD = "correct horse battery staple"
WRONG = "not-the-password-9f3a"


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    certs = {
        "plant": make_cert_pair(d, "plant", "urn:evap-metafilter:opcua-plant", server=True),
        "impostor": make_cert_pair(d, "impostor", "urn:evap-metafilter:opcua-plant",
                                   server=True),
        "bridge": make_cert_pair(d, "bridge", DEFAULT_APPLICATION_URI),
        "stranger": make_cert_pair(d, "stranger", DEFAULT_APPLICATION_URI),
    }
    return d, certs


@pytest.fixture
def plant(pki, tmp_path):
    d, certs = pki
    trust = tmp_path / "plant-pki" / "trusted"
    trust.mkdir(parents=True)
    shutil.copy(certs["bridge"].certificate, trust)
    p = ThreadedPlant(n=1, port=free_port(), seed=5, certificate=certs["plant"].certificate,
                      private_key=certs["plant"].private_key, trust=trust, user="bridge",
                      password=PASSWORD)
    p.start()
    p.advance()
    p.trust = trust
    yield p
    p.close()


@pytest.fixture(scope="module")
def svc(serve):
    return serve(EVAP_ZENOH="off")


def _bridge(tmp_path, plant, svc, pki, client="bridge", server="plant", password=PASSWORD,
            security=True, session="secure-0"):
    _, certs = pki
    sec = "\n".join([
        "[security]", f'certificate = "{certs[client].certificate}"',
        f'private_key = "{certs[client].private_key}"',
        f'server_certificate = "{certs[server].certificate}"',
        f'rejected_dir = "{tmp_path / "bridge-rejected"}"',
        'user = "bridge"', 'password_env = "EVAP_TEST_OPCUA_PASSWORD"', ""]) if security else ""
    path = tmp_path / "map.toml"
    path.write_text(bridge_table(plant.srv.url, svc.url) + sec
                    + plant_table(plant, 0, session, "ekf"))
    return start_bridge(path, tmp_path / "bridge.log", EVAP_TEST_OPCUA_PASSWORD=password)


def _endpoints(url: str) -> list[tuple[str, str]]:
    async def get():
        return await Client(url).connect_and_get_server_endpoints()
    return sorted({(ep.SecurityPolicyUri.rsplit("#", 1)[-1], ep.SecurityMode.name)
                   for ep in asyncio.run(get())})


def test_encrypted_and_authenticated(tmp_path, plant, svc, pki):
    assert _endpoints(plant.srv.url) == [("Basic256Sha256", "Sign"),
                                         ("Basic256Sha256", "SignAndEncrypt")]
    bridge = _bridge(tmp_path, plant, svc, pki)
    try:
        drive(plant, 3)
    finally:
        assert bridge.stop() == 0, bridge.log()
    assert [w["k"] for w in plant.estimates(0)][-1] == session_k(svc.url, "secure-0")
    assert PASSWORD not in bridge.log()


def test_an_unknown_bridge_certificate_is_refused_and_says_which_file(tmp_path, plant, svc,
                                                                      pki):
    _, certs = pki
    bridge = _bridge(tmp_path, plant, svc, pki, client="stranger", session="secure-1")
    try:
        wait_for(lambda: "refused the bridge's certificate" in bridge.log(), 60, "the refusal")
        log = bridge.log()
        assert str(certs["stranger"].certificate) in log and "trust that file" in log
        assert not plant.estimates(0) and session_k(svc.url, "secure-1") in (None, -1)
        # The plant kept what it refused, and said where: trusting that file lets it in.
        assert len(plant.srv.rejected) >= 1
        saved = plant.srv.rejected[0]
        assert saved.read_bytes() == certs["stranger"].certificate.read_bytes()
        shutil.move(saved, plant.trust / saved.name)
        drive(plant, 2)
    finally:
        assert bridge.stop() == 0, bridge.log()


def test_an_unknown_server_certificate_is_refused_and_says_which_file(tmp_path, plant, svc,
                                                                      pki):
    _, certs = pki
    bridge = _bridge(tmp_path, plant, svc, pki, server="impostor", session="secure-2")
    try:
        wait_for(lambda: "does not trust" in bridge.log(), 60, "the refusal")
    finally:
        assert bridge.stop() == 0, bridge.log()
    saved = list((tmp_path / "bridge-rejected").glob("server-*.der"))
    assert len(saved) == 1
    assert saved[0].read_bytes() == certs["plant"].certificate.read_bytes()
    log = bridge.log()
    assert f"trust the file {saved[0]}" in log and "server_certificate" in log
    assert not plant.estimates(0) and not plant.writes(0)
    assert session_k(svc.url, "secure-2") in (None, -1)  # refused before any sample


@pytest.mark.parametrize("case", ["wrong_password", "no_security"])
def test_refused(tmp_path, plant, svc, pki, case):
    if case == "wrong_password":
        bridge = _bridge(tmp_path, plant, svc, pki, password=WRONG, session=f"secure-{case}")
        expected = "refused user 'bridge'"
    else:
        bridge = _bridge(tmp_path, plant, svc, pki, security=False, session=f"secure-{case}")
        expected = "offers no unencrypted endpoint"
    try:
        wait_for(lambda: expected in bridge.log(), 60, f"the refusal ({expected})")
    finally:
        assert bridge.stop() == 0, bridge.log()
    assert not plant.writes(0)
    assert WRONG not in bridge.log()


def test_the_access_key_is_sent(tmp_path, serve):
    """With a keys file at the service (SPEC 7), the bridge's key (api_key_file) opens and
    feeds its session (named <tenant>.<session> by the service; a restarted bridge finds it
    and goes on); without a key the bridge says what to set and sends nothing."""
    keys = tmp_path / "keys.txt"
    r = subprocess.run([sys.executable, "-m", "service.keys", "add", "plant-a", "--role",
                        "writer", "--file", str(keys)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60, check=True)
    key_file = tmp_path / "bridge.key"
    key_file.write_text(r.stdout.strip())
    key_file.chmod(0o600)
    svc = serve(EVAP_ZENOH="off", EVAP_API_KEYS=str(keys))
    plant = ThreadedPlant(n=1, port=free_port(), seed=9)
    plant.start()
    plant.advance()
    try:
        for run, with_key in enumerate((False, True, True)):  # the third adopts the session
            path = tmp_path / f"map-{run}.toml"
            path.write_text(bridge_table(plant.srv.url, svc.url, extra=f'api_key_file = '
                                         f'"{key_file}"' if with_key else "")
                            + plant_table(plant, 0, "keyed-0", "ekf"))
            bridge = start_bridge(path, tmp_path / f"bridge-{run}.log")
            try:
                if with_key:
                    drive(plant, 3)
                else:
                    wait_for(lambda b=bridge: "set api_key_env" in b.log(), 60, "the 401")
                    assert not plant.estimates(0)
            finally:
                assert bridge.stop() == 0, bridge.log()
            assert r.stdout.strip() not in bridge.log()  # the key is never logged
        got = httpx.get(f"{svc.url}/sessions/plant-a.keyed-0", timeout=10,  # SPEC 7's naming
                        headers={"authorization": f"Bearer {r.stdout.strip()}"})
        ks = [w["k"] for w in plant.estimates(0)]
        assert ks == list(range(len(ks)))  # one session over both keyed runs
        assert got.status_code == 200 and got.json()["k"] == ks[-1]
    finally:
        plant.close()


def test_over_zenoh_the_plants_zenoh_user_is_its_credential(tmp_path, serve):
    """The service a Zenoh router with users (SPEC 7): the bridge over Zenoh with its user's
    password (zenoh_password_env) feeds the session <user>.<name> that the ACL grants it; with
    a wrong password it cannot connect, says the service is not there, and sends nothing
    (the estimates node is never written); the password is never logged."""
    users = tmp_path / "users.txt"
    users.write_text(f"acme:{PASSWORD}\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    svc = serve(EVAP_ZENOH="on", EVAP_ZENOH_MODE="router", EVAP_ZENOH_USERS=str(users),
                EVAP_ZENOH_LISTEN=endpoint)
    wait_for(lambda: httpx.get(svc.url + "/readyz").json()["zenoh"]["up"], 60,
             "the service's Zenoh router")
    plant = ThreadedPlant(n=1, port=free_port(), seed=13)
    plant.start()
    plant.advance()
    try:
        for run, password in enumerate((WRONG, PASSWORD)):
            path = tmp_path / f"map-{run}.toml"
            path.write_text(bridge_table(plant.srv.url, endpoint, extra='zenoh_user = "acme"\n'
                                         'zenoh_password_env = "EVAP_TEST_ZENOH_PASSWORD"')
                            + plant_table(plant, 0, "acme.zenoh-0", "ekf"))
            bridge = start_bridge(path, tmp_path / f"bridge-{run}.log",
                                  EVAP_TEST_ZENOH_PASSWORD=password)
            try:
                if password == PASSWORD:
                    drive(plant, 3)
                else:
                    wait_for(lambda b=bridge: "no estimation service subscribed" in b.log(), 60,
                             "the bridge to say the service is not there")
                    plant.advance()
                    assert not plant.estimates(0)
            finally:
                assert bridge.stop() == 0, bridge.log()
            assert PASSWORD not in bridge.log() and WRONG not in bridge.log()
        ks = [w["k"] for w in plant.estimates(0)]
        assert ks == list(range(len(ks))) and len(ks) >= 3
    finally:
        plant.close()
