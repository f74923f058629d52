"""What an httpx client costs to make, and what waiting for a server's start costs the waiter
(JSON out): the reason the tests read CA certificates from the system's hashed directory.

    python -m benchmarks.http_client_cost [--clients 50] [--json runs/http_client_cost.json]

httpx builds an SSL context for every client, and its top-level functions (``httpx.get``)
are a client each. With ``SSL_CERT_FILE`` (a CA bundle) the context parses the whole bundle;
with only ``SSL_CERT_DIR`` (a hashed directory) it reads a certificate when a TLS peer is
verified. Measured: the process CPU time of making ``--clients`` clients either way, and of
polling ``/healthz`` every 20 ms (``benchmarks.harness.wait_for``) while an EKF-only server
starts, either way. Each measurement runs in a fresh interpreter with that environment.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from benchmarks.harness import ROOT, emit

BUNDLE = "/etc/ssl/certs/ca-certificates.crt"
HASHED_DIR = "/etc/ssl/certs"

CHILD = r"""
import json, sys, time
import httpx
n = int(sys.argv[1])
t = time.process_time()
for _ in range(n):
    httpx.Client().close()
per_client_ms = (time.process_time() - t) / n * 1e3
import tempfile
from pathlib import Path
from benchmarks.harness import start_uvicorn
log = Path(tempfile.mkdtemp()) / "uvicorn.log"
t = time.process_time()
server = start_uvicorn("service.app:app", log, EVAP_ZENOH="off", EVAP_MODEL="/nonexistent",
                       EVAP_STATE="off", EVAP_DEFAULT_BACKEND="ekf",
                       EVAP_MODELS=tempfile.mkdtemp())
waiting_cpu_s = time.process_time() - t
server.stop()
print(json.dumps({"per_client_ms": per_client_ms, "waiting_for_a_start_cpu_s": waiting_cpu_s}))
"""


def measure(env: dict[str, str], clients: int) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(clients)], cwd=ROOT, env=env,
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.http_client_cost",
                                 description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--json", help="also write the report here")
    args = ap.parse_args()
    if not (os.path.isfile(BUNDLE) and os.path.isdir(HASHED_DIR)):
        sys.exit(f"needs the system's CA bundle {BUNDLE} and hashed directory {HASHED_DIR}")
    base = {k: v for k, v in os.environ.items() if k not in ("SSL_CERT_FILE", "SSL_CERT_DIR")}
    base["OMP_NUM_THREADS"] = "1"
    bundle = measure({**base, "SSL_CERT_FILE": BUNDLE}, args.clients)
    hashed = measure({**base, "SSL_CERT_DIR": HASHED_DIR}, args.clients)
    emit({"clients": args.clients, "ca_bundle_file": bundle, "ca_hashed_directory": hashed,
          "per_client_ratio": hashed["per_client_ms"] / bundle["per_client_ms"],
          "waiting_ratio": hashed["waiting_for_a_start_cpu_s"]
          / bundle["waiting_for_a_start_cpu_s"]}, args.json)


if __name__ == "__main__":
    main()
