"""Authenticated Zenoh (SPEC 7) with real peers on loopback: the service is the router
(``EVAP_ZENOH_MODE=router``), plants connect in client mode with a user and password
(``EVAP_ZENOH_USERS``), and the access control the service installs decides what reaches
whom. Checked: a participant without valid credentials cannot connect (TCP and TLS); two
tenants with 100 sessions each reach only their own (samples in, estimates out); a plant
user reaches only its own session; a forged ``x_hat`` from a plant reaches no other
subscriber; the TLS endpoint works with certificates this test makes (``cryptography``); a
malformed users file stops the start.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import queue
import subprocess
import sys
import time

import httpx
import pytest
from conftest import MISSING_MODEL, ROOT, experiments, free_port, wait_for

from service.access.keyfile import Role, add_key
from service.zenoh.access import UsersFileError, read_users

zenoh = pytest.importorskip("zenoh")

USERS = {"acme": "pw-acme-1", "bob": "pw-bob-2", "acme.plant9": "pw-plant-9"}
N_PER_TENANT = 100
SAMPLE = json.dumps({"u": [191.713, 215.888], "y": [49.9]})


def make_certs(d) -> dict[str, str]:
    """A CA and a server certificate for IP 127.0.0.1 that it signs (EC P-256, PEM files)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name("evap test CA")).issuer_name(name("evap "
          "test CA")).public_key(ca_key.public_key()).serial_number(1)
          .not_valid_before(now - datetime.timedelta(hours=1))
          .not_valid_after(now + datetime.timedelta(days=1))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    cert = (x509.CertificateBuilder().subject_name(name("127.0.0.1")).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(2)
            .not_valid_before(now - datetime.timedelta(hours=1))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName(
                [x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(ca_key, hashes.SHA256()))
    paths = {"ca": d / "ca.pem", "cert": d / "server.pem", "key": d / "server.key"}
    paths["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths["cert"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    paths["key"].write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                               serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
    return {k: str(v) for k, v in paths.items()}


@pytest.fixture(scope="module")
def setup(serve, tmp_path_factory):
    d = tmp_path_factory.mktemp("zenoh-access")
    users = d / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    certs = make_certs(d)
    config = d / "zenoh.json5"
    config.write_text(json.dumps({"transport": {"link": {"tls": {
        "listen_certificate": certs["cert"], "listen_private_key": certs["key"]}}}}))
    keys_path = d / "keys.txt"
    keys = {t: add_key(keys_path, t, Role.writer) for t in ("acme", "bob")}
    keys["admin"] = add_key(keys_path, "ops", Role.admin)
    tcp, tls = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    server = serve(EVAP_ZENOH="on", EVAP_ZENOH_MODE="router", EVAP_ZENOH_USERS=str(users),
                   EVAP_ZENOH_CONFIG=str(config), EVAP_ZENOH_LISTEN=f"{tcp},{tls}",
                   EVAP_API_KEYS=str(keys_path), EVAP_DEFAULT_BACKEND="ekf")
    wait_for(lambda: httpx.get(server.url + "/readyz").json()["zenoh"]["up"],
             what="the service's Zenoh router")
    return {"server": server, "tcp": tcp, "tls": tls, "certs": certs, "keys": keys}


def client_config(endpoint: str, user: str | None = None, password: str | None = None,
                  ca: str | None = None, mode: str = "client"):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if ca is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(ca))
    return conf


def open_as(setup, user: str, endpoint: str | None = None, **kw):
    return zenoh.open(client_config(endpoint or setup["tcp"], user, USERS[user], **kw))


class Inbox:
    """Everything a subscriber gets, as (key, payload text); callbacks only queue."""

    def __init__(self):
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.items: list[tuple[str, str]] = []

    def __call__(self, sample) -> None:
        self.q.put((str(sample.key_expr), sample.payload.to_string()))

    def drain(self) -> list[tuple[str, str]]:
        while True:
            try:
                self.items.append(self.q.get_nowait())
            except queue.Empty:
                return self.items


def http(setup, who: str) -> httpx.Client:
    return httpx.Client(base_url=setup["server"].url, timeout=30.0,
                        headers={"Authorization": f"Bearer {setup['keys'][who]}"})


def known_subscriber(setup, tenant: str, inbox: Inbox) -> None:
    """Return once the service publishes to ``inbox``'s subscriber: an estimate of a probe
    session of ``tenant``, fed over HTTP, came through (before that it goes nowhere)."""
    with http(setup, tenant) as c:
        probe = c.post("/sessions", json={"backend": "ekf"}).json()["session_id"]

        def arrived() -> bool:
            c.post(f"/sessions/{probe}/samples", content=SAMPLE,
                   headers={"content-type": "application/json"})
            time.sleep(0.05)
            return any(k == f"evap/{probe}/x_hat" for k, _ in inbox.drain())

        wait_for(arrived, timeout=30.0, what=f"the service to see {tenant}'s subscriber")
        c.delete(f"/sessions/{probe}")
    inbox.items.clear()


@pytest.mark.parametrize(("user", "password", "mode"), [
    (None, None, "client"), ("acme", "wrong", "client"), ("eve", "anything", "client"),
    ("acme", "", "client"), (None, None, "peer"), ("bob", "pw-acme-1", "peer")],
    ids=["no credentials", "wrong password", "unknown user", "empty password",
         "peer without credentials", "another user's password"])
def test_no_connection_without_valid_credentials(setup, user, password, mode):
    conf = client_config(setup["tcp"], user, password, mode=mode)
    # a peer starts without a connection unless told to fail (a client always fails)
    conf.insert_json5("connect/exit_on_failure", "true")
    conf.insert_json5("connect/timeout_ms", "3000")
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def test_tls_endpoint_with_the_test_made_certificates(setup):
    with pytest.raises(zenoh.ZError):  # a client that does not trust the CA
        open_as(setup, "acme", setup["tls"])
    with pytest.raises(zenoh.ZError):  # trusting it, but without credentials
        zenoh.open(client_config(setup["tls"], ca=setup["certs"]["ca"]))
    with http(setup, "acme") as c:
        sid = c.post("/sessions", json={"backend": "ekf", "session_id": "tls"}).json()[
            "session_id"]
    with open_as(setup, "acme", setup["tls"], ca=setup["certs"]["ca"]) as z:
        inbox = Inbox()
        sub = z.declare_subscriber("evap/acme.$*/x_hat", inbox)
        known_subscriber(setup, "acme", inbox)
        pub = z.declare_publisher(f"evap/{sid}/samples")
        wait_for(lambda: pub.matching_status.matching, what="the service's subscriber")
        data = experiments(1, 5, seed=11)
        for k in range(5):
            pub.put(json.dumps({"u": data["u"][0, k].tolist(), "y": data["y"][0, k].tolist()}))
        mine = f"evap/{sid}/x_hat"
        wait_for(lambda: sum(k == mine for k, _ in inbox.drain()) >= 5, what="5 estimates")
        assert [json.loads(p)["k"] for k, p in inbox.items if k == mine] == list(range(5))
        sub.undeclare()
        pub.undeclare()
    with http(setup, "acme") as c:
        c.delete(f"/sessions/{sid}")


def test_two_tenants_with_100_sessions_each_reach_only_their_own(setup):
    names = [f"z{i:03d}" for i in range(N_PER_TENANT)]
    tenants = ("acme", "bob")
    inboxes, sessions, subs = {}, {}, []
    # each tenant's samples carry its own y, so a message is known by its sender
    mark = {"acme": json.dumps({"u": [191.7, 215.9], "y": [49.1]}),
            "bob": json.dumps({"u": [191.7, 215.9], "y": [50.2]})}
    for t in tenants:
        sessions[t] = open_as(setup, t)
        inboxes[t] = Inbox()
        # a subscriber on everything: access control lets through its own sessions' only
        subs += [sessions[t].declare_subscriber(k, inboxes[t])
                 for k in ("evap/**", "evap/*/x_hat", f"evap/{t}.$*/x_hat")]
        known_subscriber(setup, t, inboxes[t])
    try:
        for me, other in (("acme", "bob"), ("bob", "acme")):
            z = sessions[me]
            for n in names:  # into the other tenant's sessions first: all refused
                z.put(f"evap/{other}.{n}/samples", mark[me])
            for n in names:
                z.put(f"evap/{me}.{n}/samples", mark[me])
        for t in tenants:
            # 3 subscribers, 100 sessions: each estimate arrives once per matching subscriber
            want = {f"evap/{t}.{n}/x_hat" for n in names}
            wait_for(lambda t=t, want=want: want <= {k for k, _ in inboxes[t].drain()},
                     timeout=60.0, what=f"{t}'s 100 estimates")
        with http(setup, "admin") as admin:
            for t in tenants:
                for n in names:  # one sample each: the other tenant's never arrived
                    assert admin.get(f"/sessions/{t}.{n}").json()["k"] == 0, f"{t}.{n}"
        for t in tenants:
            got = inboxes[t].drain()
            # the other tenant's keys only with the session's own puts (Zenoh delivers a
            # session's puts to its own subscribers locally): nothing came from the network
            foreign = [(k, p) for k, p in got if not k.startswith(f"evap/{t}.")]
            assert got and all(p == mark[t] for _, p in foreign), foreign[:3]
            assert all(json.loads(p)["backend"] == "ekf" for k, p in got if k.endswith("x_hat"))
        # and over REST, each tenant lists its own 100 Zenoh-created sessions only
        for t in tenants:
            with http(setup, t) as c:
                listed = c.get("/sessions").json()["sessions"]
                assert sorted(listed) == sorted(f"{t}.{n}" for n in names)
                for sid in listed:
                    c.delete(f"/sessions/{sid}")
    finally:
        for s in subs:
            s.undeclare()
        for z in sessions.values():
            z.close()


def test_a_forged_estimate_reaches_no_other_subscriber(setup):
    """Plant user ``acme.plant9`` and tenant user ``acme`` both try to publish estimates;
    the control room (another ``acme`` session) and bob receive only the service's."""
    with http(setup, "acme") as c:
        for name in ("p1", "plant9"):
            c.post("/sessions", json={"backend": "ekf", "session_id": name})
    room, plant, tenant, bob = (open_as(setup, u) for u in ("acme", "acme.plant9", "acme",
                                                             "bob"))
    room_in, bob_in, plant_in = Inbox(), Inbox(), Inbox()
    subs = [room.declare_subscriber("evap/acme.$*/x_hat", room_in),
            bob.declare_subscriber("evap/**", bob_in),
            plant.declare_subscriber("evap/acme.plant9/x_hat", plant_in),
            plant.declare_subscriber("evap/acme.plant9/error", plant_in)]
    try:
        known_subscriber(setup, "acme", room_in)
        with http(setup, "acme") as c:  # until the service knows the plant's subscriber
            n_http = 0

            def plant_sees() -> bool:
                nonlocal n_http
                c.post("/sessions/acme.plant9/samples", content=SAMPLE,
                       headers={"content-type": "application/json"})
                n_http += 1
                time.sleep(0.05)
                return bool(plant_in.drain())

            wait_for(plant_sees, what="the service to see the plant's subscriber")
        plant_in.items.clear()
        def forged(by: str) -> str:
            return json.dumps({"session_id": "acme.p1", "k": 999, "x_hat": [0.0, 0.0],
                               "x_std": [0.0, 0.0], "backend": "ekf", "forged": by})

        for z, by, key in [(plant, "plant", "evap/acme.plant9/x_hat"),
                           (plant, "plant", "evap/acme.p1/x_hat"),
                           (tenant, "tenant", "evap/acme.p1/x_hat"),
                           (tenant, "tenant", "evap/acme.p1/error"),
                           (bob, "bob", "evap/acme.p1/x_hat")]:
            z.put(key, forged(by))
        # the plant user reaches its own session only, not another of its tenant's
        plant.put("evap/acme.p1/samples", SAMPLE)
        plant.put("evap/acme.plant9/samples", SAMPLE)
        plant.put("evap/acme.plant9/samples", '{"u": [1, 2]}')  # malformed: an error for it
        wait_for(lambda: {("evap/acme.plant9/x_hat", n_http), ("evap/acme.plant9/error", None)}
                 <= {(k, json.loads(p).get("k")) for k, p in plant_in.drain()
                     if "forged" not in p}, what="the plant's estimate and error")
        # a real estimate of p1 after the forgeries: once it is in, the forgeries had time
        with http(setup, "acme") as c:
            c.post("/sessions/acme.p1/samples", content=SAMPLE,
                   headers={"content-type": "application/json"})
        wait_for(lambda: any(k == "evap/acme.p1/x_hat" for k, _ in room_in.drain()),
                 what="p1's estimate in the control room")
        assert all("forged" not in p for _, p in room_in.drain()), room_in.items
        assert all(json.loads(p)["k"] == 0 for k, p in room_in.items if k.endswith("p1/x_hat"))
        # bob's subscriber got bob's own put (delivered in its session) and nothing else
        assert [json.loads(p).get("forged") for _, p in bob_in.drain()] == ["bob"]
        assert all(json.loads(p).get("forged") in (None, "plant") for _, p in plant_in.drain())
        with http(setup, "acme") as c:
            assert c.get("/sessions/acme.p1").json()["k"] == 0  # the plant's sample: refused
            assert c.get("/sessions/acme.plant9").json()["k"] == n_http
            for name in ("p1", "plant9"):
                c.delete(f"/sessions/acme.{name}")
    finally:
        for s in subs:
            s.undeclare()
        for z in (room, plant, tenant, bob):
            z.close()


def test_replay_over_the_authenticated_router(setup, tmp_path):
    from training.io import save_experiments

    path = tmp_path / "set.npz"
    save_experiments(path, experiments(1, 30, seed=12))
    env = {**os.environ, "EVAP_API_KEY": setup["keys"]["acme"], "EVAP_ZENOH_USER": "acme",
           "EVAP_ZENOH_PASSWORD": USERS["acme"]}
    r = subprocess.run([sys.executable, "-m", "clients.replay", "--test-set", str(path),
                        "--url", setup["server"].url, "--via", "zenoh", "--zenoh-mode", "client",
                        "--connect", setup["tcp"], "--backend", "ekf", "--every", "30"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["samples"] == 30 and summary["session_id"].startswith("acme.replay-")


BAD_USERS = [("no colon", "acme\n", 1, "expected 'user:password'"),
             ("comment", "# plants\nacme:pw\n", 1, "expected 'user:password'"),
             ("blank line", "acme:pw\n\nbob:pw\n", 2, "expected 'user:password'"),
             ("empty password", "acme:\n", 1, "empty password"),
             ("bad name", "ac*me:pw\n", 1, "user 'ac*me'"),
             ("twice", "acme:a\nbob:b\nacme:c\n", 3, "again (first on line 1)")]


@pytest.mark.parametrize(("case", "text", "line", "why"), BAD_USERS, ids=[c[0] for c in BAD_USERS])
def test_malformed_users_file_names_file_and_line(tmp_path, case, text, line, why):
    path = tmp_path / "users.txt"
    path.write_text(text)
    with pytest.raises(UsersFileError) as e:
        read_users(path)
    assert f"{path}:{line}:" in str(e.value) and why in str(e.value)


def test_malformed_users_file_stops_the_start(tmp_path):
    path = tmp_path / "users.txt"
    path.write_text("acme:pw\nbob\n")
    run = subprocess.run(
        [sys.executable, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1", "--port",
         str(free_port())], cwd=ROOT, capture_output=True, text=True, timeout=120,
        env={**os.environ, "EVAP_ZENOH_MODE": "router", "EVAP_ZENOH_USERS": str(path),
             "EVAP_ZENOH_LISTEN": f"tcp/127.0.0.1:{free_port()}", "EVAP_MODEL": MISSING_MODEL})
    assert run.returncode != 0
    assert f"{path}:2: expected 'user:password'" in run.stderr + run.stdout
