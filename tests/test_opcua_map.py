"""The bridge's map file (every mistake is an error that names the key; the lengths of a
plant's node lists are its class's) and its sampling rule (the reading in force at the tick's
time; gaps for Bad, stale, missing and non-numbers)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
from conftest import ROOT

from clients.opcua import sampling
from clients.opcua.mapfile import MapError, Secret, load, parse

PLANT = """
[[plant]]
session = "evap-7"
backend = "ekf"
u = ["ns=2;s=P7.P100", {node = "ns=2;s=P7.F200", scale = 16.5, offset = 1.0}]
y = ["ns=2;s=P7.P2"]
x_hat = ["ns=2;s=P7.X2_hat", "ns=2;s=P7.P2_hat"]
"""
BRIDGE = '[bridge]\nserver = "opc.tcp://127.0.0.1:4840"\nservice = "http://127.0.0.1:8000"\n'


def _load(tmp_path, text: str):
    path = tmp_path / "map.toml"
    path.write_text(text)
    return load(path)


def test_a_minimal_map(tmp_path):
    cfg = _load(tmp_path, BRIDGE + PLANT)
    p = cfg.plants[0]
    assert (cfg.period_s, cfg.stale_s, cfg.buffer, cfg.security.policy) == (1.0, 5.0, 3600,
                                                                              "None")
    assert p.u[1].node == "ns=2;s=P7.F200" and (p.u[1].scale, p.u[1].offset) == (16.5, 1.0)
    assert p.server == "opc.tcp://127.0.0.1:4840" and p.x_std is None and p.stale_s == 5.0


ZBRIDGE = BRIDGE.replace("http://127.0.0.1:8000", "tcp/127.0.0.1:7447")


def test_a_zenoh_service(tmp_path, monkeypatch):
    monkeypatch.setenv("EVAP_TEST_ZENOH_PW", "s3cret")
    cfg = _load(tmp_path, BRIDGE.replace("http://127.0.0.1:8000", "tls/127.0.0.1:7447")
                + 'zenoh_user = "p7"\nzenoh_password_env = "EVAP_TEST_ZENOH_PW"\n' + PLANT)
    assert cfg.over_zenoh and cfg.service == "tls/127.0.0.1:7447"
    assert (cfg.zenoh_mode, cfg.zenoh_user, cfg.zenoh_password.reveal()) == ("client", "p7",
                                                                              "s3cret")
    assert "s3cret" not in repr(cfg)
    assert not _load(tmp_path, BRIDGE + PLANT).over_zenoh


@pytest.mark.parametrize("text, message", [
    (BRIDGE.replace("server", "sever") + PLANT, "unknown key(s) sever"),
    (BRIDGE + PLANT.replace('"ekf"', '"kalman"'), "backend = 'kalman'"),
    (BRIDGE + PLANT.replace('y = ["ns=2;s=P7.P2"]', 'y = []'),
     "y: a list of 1 node(s) expected, one per output of plant class 'evaporator' (P2)"),
    (BRIDGE + PLANT.replace('"ns=2;s=P7.P2"]', '"P7.P2 on ns 2"]'), "not an OPC UA node id"),
    (BRIDGE + PLANT.replace("scale = 16.5", "scale = 0"), "scale = 0"),
    (BRIDGE + PLANT.replace('"evap-7"', '"evap/7"'), "session = 'evap/7'"),
    (BRIDGE + PLANT + PLANT, "session 'evap-7' is mapped twice"),
    (BRIDGE + PLANT.replace("P7.X2_hat", "P7.P2"), "used twice: ns=2;s=P7.P2"),
    (ZBRIDGE + 'api_key = "k"\n' + PLANT,
     "api_key is the REST service's"),
    (ZBRIDGE + 'zenoh_user = "p7"\n' + PLANT, "zenoh_user and zenoh_password"),
    (BRIDGE.replace("http://127.0.0.1:8000", "tcp/10.1.2.3:7447") + 'zenoh_user = "p7"\n'
     'zenoh_password = "pw"\n' + PLANT, "in clear to 10.1.2.3: use a tls/ endpoint"),
    (BRIDGE.replace("http://127.0.0.1:8000", "tcp/127.0.0.1") + PLANT, "tcp/HOST:PORT"),
    (ZBRIDGE + 'zenoh_mode = "router"\n' + PLANT, "zenoh_mode = 'router'"),
    (ZBRIDGE
     + PLANT.replace('backend = "ekf"', 'backend = "ekf"\nparams = {UA2 = 7.1}'),
     "only the REST service takes"),
    (BRIDGE + 'zenoh_user = "p7"\n' + PLANT, "is a REST URL"),
    (BRIDGE.replace("127.0.0.1:8000", "10.1.2.3:8000") + 'api_key = "k"\n' + PLANT,
     "in clear to 10.1.2.3"),
    (BRIDGE + "period_s = 0\n" + PLANT, "period_s = 0: must be > 0"),
    (BRIDGE, "no [[plant]] table"),
    (BRIDGE + '[security]\ncertificate = "c.der"\nprivate_key = "k.pem"\n' + PLANT,
     "needs server_certificate"),
    (BRIDGE + '[security]\nuser = "bridge"\n' + PLANT, "user and password"),
    (BRIDGE + '[security]\nuser = "bridge"\npassword_env = "EVAP_NOT_SET_ANYWHERE"\n' + PLANT,
     "EVAP_NOT_SET_ANYWHERE is not set"),
    (BRIDGE.replace("127.0.0.1:4840", "10.1.2.3:4840")
     + '[security]\nuser = "bridge"\npassword = "pw"\n' + PLANT, "without encryption"),
    ("[bridge\n", "not valid TOML"),
])
def test_mistakes_are_errors_that_say_where(tmp_path, text, message):
    with pytest.raises(MapError) as e:
        _load(tmp_path, text)
    assert message in str(e.value)
    assert str(tmp_path / "map.toml") in str(e.value)


QT_PLANT = """
[[plant]]
session = "qt-1"
plant = "quadruple_tank"
u = ["ns=2;s=Q.v1", "ns=2;s=Q.v2"]
y = ["ns=2;s=Q.y1", "ns=2;s=Q.y2"]
x_hat = ["ns=2;s=Q.h1_hat", "ns=2;s=Q.h2_hat", "ns=2;s=Q.h3_hat", "ns=2;s=Q.h4_hat"]
x_std = ["ns=2;s=Q.h1_std", "ns=2;s=Q.h2_std", "ns=2;s=Q.h3_std", "ns=2;s=Q.h4_std"]
"""


def test_a_plant_of_another_class(tmp_path):
    cfg = _load(tmp_path, BRIDGE + QT_PLANT + PLANT)
    qt, evap = cfg.plants
    assert (qt.plant, evap.plant) == ("quadruple_tank", "evaporator")  # the default
    assert (len(qt.u), len(qt.y), len(qt.x_hat), len(qt.x_std)) == (2, 2, 4, 4)
    assert qt.plant_class.state_names == ("h1", "h2", "h3", "h4")


@pytest.mark.parametrize("change, message", [
    (('y = ["ns=2;s=Q.y1", "ns=2;s=Q.y2"]', 'y = ["ns=2;s=Q.y1"]'),
     "session 'qt-1' y: a list of 2 node(s) expected, one per output of plant class "
     "'quadruple_tank' (y1, y2), in that order; 1 given"),
    (('"ns=2;s=Q.h3_hat", "ns=2;s=Q.h4_hat"]', ']'),
     "x_hat: a list of 4 node(s) expected, one per state of plant class 'quadruple_tank' "
     "(h1, h2, h3, h4), in that order; 2 given"),
    (('u = ["ns=2;s=Q.v1", "ns=2;s=Q.v2"]', 'u = "ns=2;s=Q.v1"'),
     "u: a list of 2 node(s) expected, one per input of plant class 'quadruple_tank' "
     "(v1, v2), in that order; got str"),
    (('x_std = ["ns=2;s=Q.h1_std", ', 'x_std = ['), "x_std: a list of 4 node(s)"),
    (('plant = "quadruple_tank"', 'plant = "quadruple_tanks"'),
     "plant = 'quadruple_tanks': unknown plant class 'quadruple_tanks'"),
    (('plant = "quadruple_tank"', 'plant = "classes/missing.py"'),
     "plant-class file"),
    (('plant = "quadruple_tank"', 'plant = "quadruple_tank"\nparams = {UA2 = 7.1}'),
     "params: unknown parameter 'UA2'"),
])
def test_a_plants_lists_follow_its_class(tmp_path, change, message):
    with pytest.raises(MapError) as e:
        _load(tmp_path, BRIDGE + QT_PLANT.replace(*change))
    assert message in str(e.value)
    assert str(tmp_path / "map.toml") in str(e.value)


TWO_TANKS = """
from plants.declaration import PlantClass

def f(x, u, p, m):
    q1 = p.a1 * m.sqrt(2 * 981 * m.fmax(x[0], 0.0))
    q2 = p.a2 * m.sqrt(2 * 981 * m.fmax(x[1], 0.0))
    return ((p.k * u[0] - q1) / 30.0, (q1 - q2) / 30.0)

def h(x, u, p, m):
    return (0.5 * x[1],)

PLANT = PlantClass(
    name="two_tanks", description="two tanks in series, the lower level measured", Ts=5.0,
    states=[("h1", "cm", 0, 40), ("h2", "cm", 0, 40)],
    inputs=[("v", "V", 0, None)], outputs=[("y", "V", None, None)],
    params={"a1": (0.07, 0.1), "a2": (0.06, 0.1), "k": (3.3, 0.1)}, f=f, h=h,
    x_s=[(9.9 / 0.07) ** 2 / 1962, (9.9 / 0.06) ** 2 / 1962], u_s=[3.0],
    x0_spread=0.2, u_amplitude=[1.0], Q=[0.01, 0.01], R=[0.0025], P0=[4, 4], T=200)
"""


def test_a_plant_class_file_relative_to_the_map(tmp_path):
    (tmp_path / "classes").mkdir()
    (tmp_path / "classes" / "two_tanks.py").write_text(TWO_TANKS)
    cfg = _load(tmp_path, BRIDGE + """
[[plant]]
session = "tt"
plant = "classes/two_tanks.py"
u = ["ns=2;s=T.v"]
y = ["ns=2;s=T.y"]
x_hat = ["ns=2;s=T.h1_hat", "ns=2;s=T.h2_hat"]
x_band95 = ["ns=2;s=T.h1_band", "ns=2;s=T.h2_band"]
""")
    p = cfg.plants[0]
    assert p.plant == "two_tanks" and p.x_std is None
    assert p.x_band95 == ("ns=2;s=T.h1_band", "ns=2;s=T.h2_band")
    assert p.write_nodes()[:4] == [*p.x_hat, *p.x_band95]


def test_secrets_never_print(tmp_path):
    os.environ["EVAP_TEST_MAP_KEY"] = "sk-very-secret"
    try:
        cfg = _load(tmp_path, BRIDGE + 'api_key_env = "EVAP_TEST_MAP_KEY"\n' + PLANT)
    finally:
        del os.environ["EVAP_TEST_MAP_KEY"]
    assert cfg.api_key.reveal() == "sk-very-secret"
    assert "sk-very-secret" not in repr(cfg) and "sk-very-secret" not in str(Secret("x"))


def test_the_cli_refuses_a_bad_map_with_exit_2(tmp_path):
    path = tmp_path / "map.toml"
    path.write_text(BRIDGE + PLANT.replace('"ekf"', '"kalman"'))
    r = subprocess.run([sys.executable, "-m", "clients.opcua_bridge", str(path)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "backend = 'kalman'" in r.stderr


# --- sampling -------------------------------------------------------------------------------

def _plant(stale_s: float = 5.0):
    return parse({"bridge": {"server": "opc.tcp://127.0.0.1:4840", "stale_s": stale_s},
                  "plant": [{"session": "p", "u": ["ns=2;s=a", {"node": "ns=2;s=b",
                                                                "scale": 2.0, "offset": -1.0}],
                             "y": ["ns=2;s=c"], "x_hat": ["ns=2;s=d", "ns=2;s=e"]}]},
                 ROOT / "map.toml").plants[0]


def _histories(readings: dict[str, list[tuple]]) -> dict[str, sampling.NodeHistory]:
    out = {}
    for node, rs in readings.items():
        h = sampling.NodeHistory()
        for received, value, status in rs:
            h.add(sampling.Reading(received, value, status == "Good", status, 1000.0 + received))
        out[node] = h
    return out


def test_a_tick_takes_the_readings_in_force_at_its_time():
    p = _plant()
    h = _histories({"ns=2;s=a": [(0.0, 190.0, "Good"), (1.5, 200.0, "Good")],
                    "ns=2;s=b": [(0.2, 100.0, "Good")],
                    "ns=2;s=c": [(0.1, 49.0, "Good"), (1.2, 50.0, "Good")]})
    # A late tick (its time 1.0, taken after the readings of 1.2 and 1.5 arrived) takes the
    # values of time 1.0; the next tick (2.0) the newer ones.
    s1 = sampling.take(p, h, 1.0, 1001.0)
    s2 = sampling.take(p, h, 2.0, 1002.0)
    assert (s1.u, s1.y, s1.source_time) == ((190.0, 2.0 * 100.0 - 1.0), (49.0,), 1000.2)
    assert (s2.u, s2.y, s2.source_time) == ((200.0, 199.0), (50.0,), 1001.5)


@pytest.mark.parametrize("readings, t_wall, reason", [
    ({"ns=2;s=c": []}, 1001.0, "no_value"),
    ({"ns=2;s=c": [(0.0, None, "BadSensorFailure")]}, 1001.0, "bad_quality"),
    ({"ns=2;s=c": [(0.0, 49.0, "UncertainLastUsableValue")]}, 1001.0, "bad_quality"),
    ({"ns=2;s=c": [(0.0, 49.0, "Good")]}, 1005.5, "stale"),
    ({"ns=2;s=c": [(0.0, "49", "Good")]}, 1001.0, "not_a_number"),
    ({"ns=2;s=c": [(0.0, float("nan"), "Good")]}, 1001.0, "not_a_number"),
    ({"ns=2;s=c": [(0.0, True, "Good")]}, 1001.0, "not_a_number"),
    ({"ns=2;s=c": [(0.0, None, sampling.DISCONNECTED)]}, 1001.0, "plant_disconnected"),
])
def test_gaps(readings, t_wall, reason):
    good = {"ns=2;s=a": [(0.0, 190.0, "Good")], "ns=2;s=b": [(0.0, 100.0, "Good")]}
    got = sampling.take(_plant(), _histories({**good, **readings}), 1.0, t_wall)
    assert isinstance(got, sampling.Gap) and got.reason == reason


def test_a_sample_has_the_classs_lengths(tmp_path):
    p = _load(tmp_path, BRIDGE + QT_PLANT).plants[0]
    h = _histories({n.node: [(0.0, 3.0 + j, "Good")] for j, n in enumerate(p.read_nodes())})
    got = sampling.take(p, h, 1.0, 1001.0)
    assert (got.u, got.y) == ((3.0, 4.0), (5.0, 6.0))


def test_stale_off_and_a_scale_that_overflows():
    p = _plant(stale_s=0.0)
    h = _histories({"ns=2;s=a": [(0.0, 190.0, "Good")], "ns=2;s=b": [(0.0, 1e308, "Good")],
                    "ns=2;s=c": [(0.0, 49.0, "Good")]})
    got = sampling.take(p, h, 1.0, 1e9)  # very old values: no staleness when stale_s = 0
    assert isinstance(got, sampling.Gap) and got.reason == "not_a_number"  # 2 * 1e308


@pytest.mark.parametrize("name", ["bridge.example.toml", "bridge-secure.example.toml"])
def test_the_example_maps_load(tmp_path, monkeypatch, name):
    from clients.opcua.certs import make_cert_pair

    shutil.copy(ROOT / "deploy" / "opcua" / name, tmp_path / name)
    make_cert_pair(tmp_path / "pki", "bridge", "urn:evap-metafilter:opcua-bridge")
    make_cert_pair(tmp_path / "pki", "plant", "urn:evap-metafilter:opcua-plant", server=True)
    monkeypatch.setenv("EVAP_API_KEY", "k")
    monkeypatch.setenv("EVAP_OPCUA_PASSWORD", "p")
    cfg = load(tmp_path / name)
    assert [p.session for p in cfg.plants] == ["evap-7"]
    assert cfg.security.encrypted == ("secure" in name)
