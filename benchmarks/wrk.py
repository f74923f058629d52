"""HTTP load with wrk (Debian's package, installed with apt if missing): 64 sessions, 64
connections, a Lua script posting one-sample bodies round robin over the sessions. Used by
:mod:`benchmarks.load` and :mod:`benchmarks.keys`."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import httpx
import numpy as np

from benchmarks.harness import pinned, start_uvicorn

N_SESSIONS = 64
U_S, Y_S = (191.713, 215.888), 49.743

LUA = """
local ids = {%(ids)s}
local bodies = {%(bodies)s}
local i = 0
request = function()
  i = i + 1
  local n = (i %% #ids) + 1
  return wrk.format("POST", "/sessions/" .. ids[n] .. "/samples",
                    %(headers)s, bodies[(i %% #bodies) + 1])
end
"""


def sample_bodies(n: int, seed: int) -> list[dict]:
    """n plausible samples around the steady state (PRBS-like +/-20 inputs, noisy y)."""
    rng = np.random.default_rng(seed)
    u = np.array(U_S) + 20.0 * rng.choice([-1.0, 1.0], size=(n, 2))
    y = Y_S + rng.normal(0.0, 1.0, size=(n, 1))
    return [{"u": uk.tolist(), "y": yk.tolist()} for uk, yk in zip(u, y, strict=True)]


def ensure_wrk() -> str:
    path = shutil.which("wrk")
    if path is None:
        print("wrk not found: installing Debian's wrk with apt-get", file=sys.stderr)
        subprocess.run(["apt-get", "install", "-y", "-qq", "wrk"], check=True)
        path = shutil.which("wrk")
    return path


def _ms(text: str) -> float:
    m = re.fullmatch(r"([\d.]+)(us|ms|s)", text)
    return float(m.group(1)) * {"us": 1e-3, "ms": 1.0, "s": 1e3}[m.group(2)]


def _lua_headers(key: str | None) -> str:
    auth = f', ["Authorization"] = "Bearer {key}"' if key else ""
    return '{["Content-Type"] = "application/json"' + auth + "}"


def _applied(http: httpx.Client, backend: str, transport: str) -> float:
    key = f'evap_samples_total{{backend="{backend}",transport="{transport}"}} '
    for line in http.get("/metrics").text.splitlines():
        if line.startswith(key):
            return float(line.split()[-1])
    return 0.0


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far, all its threads [s]."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_http(url: str, backend: str, seconds: float, threads: int,
               key: str | None = None, cpus: set[int] | None = None,
               pid: int | None = None) -> dict:
    """wrk on the sample endpoint; with the server's ``pid``, also the server's CPU time per
    sample applied (steadier than samples/s where the load generator shares the cores)."""
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    with httpx.Client(base_url=url, timeout=30.0, headers=headers) as http:
        ids = [http.post("/sessions", json={"backend": backend}).json()["session_id"]
               for _ in range(N_SESSIONS)]
        before = _applied(http, backend, "http")
        bodies = sample_bodies(256, seed=1)
        with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as f:
            f.write(LUA % {"ids": ", ".join(f'"{i}"' for i in ids),
                           "bodies": ", ".join("'" + json.dumps(b) + "'" for b in bodies),
                           "headers": _lua_headers(key)})
        cmd = [ensure_wrk(), f"-t{threads}", f"-c{N_SESSIONS}", f"-d{seconds:g}s", "--latency",
               "-s", f.name, url]
        cpu0 = cpu_seconds(pid) if pid else None
        out = subprocess.run(cmd, capture_output=True, text=True, check=True,
                             preexec_fn=pinned(cpus)).stdout
        cpu = cpu_seconds(pid) - cpu0 if pid else None
        os.unlink(f.name)
        applied = _applied(http, backend, "http") - before
        for sid in ids:
            http.delete(f"/sessions/{sid}")
    lat = dict(re.findall(r"^\s+(50|75|90|99)%\s+(\S+)\s*$", out, re.M))
    if "99" not in lat:
        raise RuntimeError(f"cannot read wrk's latency distribution:\n{out}")
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    return {"samples_per_s": float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1)),
            "p50_ms": _ms(lat["50"]), "p99_ms": _ms(lat["99"]),
            "non_2xx": int(non2xx.group(1)) if non2xx else 0, "samples_applied": applied,
            "sessions": N_SESSIONS, "connections": N_SESSIONS, "wrk_threads": threads,
            "seconds": seconds, "command": " ".join(cmd[:-3] + ["-s", "post.lua", url]),
            "wrk_cpus": None if cpus is None else sorted(cpus),
            "server_cpu_s": cpu,
            "server_cpu_us_per_sample": cpu / applied * 1e6 if cpu is not None and applied
            else None}


def bench_baseline(seconds: float, threads: int, log_dir: Path, pin: dict | None = None) -> dict:
    """wrk on :mod:`benchmarks.trivial_app` (parse a sample, answer a constant): the ceiling
    uvicorn + FastAPI give on this machine right now."""
    pin = pin or {}
    server = start_uvicorn("benchmarks.trivial_app:app", log_dir / "trivial.log",
                           ready="/docs", cpus=pin.get("service"))
    try:
        body = json.dumps(sample_bodies(1, 0)[0])
        with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as f:
            f.write(LUA % {"ids": '"a"', "bodies": "'" + body + "'",
                           "headers": _lua_headers(None)})
        cmd = [ensure_wrk(), f"-t{threads}", f"-c{N_SESSIONS}", f"-d{seconds:g}s", "--latency",
               "-s", f.name, server.url]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True,
                             preexec_fn=pinned(pin.get("client"))).stdout
        os.unlink(f.name)
    finally:
        server.stop()
    return {"requests_per_s": float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))}
