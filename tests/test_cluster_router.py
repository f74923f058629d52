"""``python -m service.router``'s command line, its refusals, and the layering rule: the core
sees only service.core.placement, never service.cluster (tests/test_cluster_membership.py runs
the router itself)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import ROOT

from service.core.placement import LocalPlacement, Placement
from service.zenoh.config import endpoint_is_loopback


def router(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.router", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


def test_help_explains_how_replicas_connect():
    out = router("--help")
    assert out.returncode == 0
    for words in ("--listen", "--config", "EVAP_REPLICA_ID", "EVAP_ZENOH_MODE=client",
                  "EVAP_ZENOH_CONNECT", "transport/link/tx/lease", "access_control"):
        assert words in out.stdout


@pytest.mark.parametrize("endpoint, loopback", [
    ("tcp/127.0.0.1:7447", True),
    ("tcp/127.0.0.2:7447", True),
    ("tcp/[::1]:7447", True),
    ("tls/localhost:7447", True),
    ("tcp/127.0.0.1:7447#iface=lo", True),
    ("quic/127.0.0.1:7447?rel=1", True),
    ("unixsock-stream//tmp/evap.sock", True),
    ("tcp/0.0.0.0:7447", False),
    ("tcp/[::]:7447", False),
    ("tcp/10.1.2.3:7447", False),
    ("tcp/router.example:7447", False),
    ("serial//dev/ttyUSB0", False),
])
def test_endpoint_is_loopback(endpoint, loopback):
    assert endpoint_is_loopback(endpoint) is loopback


@pytest.mark.parametrize("args, message", [
    (["--listen", "tcp/0.0.0.0:7447"], "refusing to listen beyond loopback on tcp/0.0.0.0"),
    (["--listen", ","], "no listen endpoint"),
    (["--config", "/nonexistent/router.json5"], "no Zenoh config file"),
])
def test_refusals_say_what_to_change(args, message):
    out = router(*args)
    assert out.returncode == 2
    assert message in out.stderr


def test_a_malformed_config_is_refused(tmp_path):
    bad = tmp_path / "router.json5"
    bad.write_text("{transport: ")
    out = router("--listen", "tcp/127.0.0.1:1", "--config", str(bad))
    assert out.returncode == 2
    assert f"cannot read the Zenoh config {bad}" in out.stderr


def test_local_placement_owns_everything():
    p = LocalPlacement("r1")
    assert isinstance(p, Placement)
    assert p.is_local("any") and p.owner("any") == "r1" and p.epoch == 0
