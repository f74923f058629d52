"""What the benchmarks need to run the service locally: free loopback ports, a uvicorn
subprocess that is up when returned, and stopped gracefully (its lifespan shutdown runs)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent


def emit(report: dict, path: str | Path | None) -> None:
    """Print a benchmark's JSON report, and write it to ``path`` too if given."""
    text = json.dumps(report, indent=2)
    print(text)
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text + "\n")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond: Callable[[], object], timeout: float = 30.0, what: str = "condition"):
    """Poll ``cond`` until it returns something truthy; fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not (v := cond()):
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)
    return v


@dataclass
class Uvicorn:
    url: str
    proc: subprocess.Popen
    zenoh_endpoint: str | None = None

    def stop(self, timeout: float = 30.0) -> None:
        stop_process(self.proc, timeout)  # graceful: the app's shutdown runs


def stop_process(proc: subprocess.Popen, timeout: float = 30.0) -> None:
    """SIGINT, then SIGKILL if ``proc`` has not exited within ``timeout`` seconds; reaped."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def pinned(cpus: set[int] | None) -> Callable[[], None] | None:
    """A ``preexec_fn`` that runs the child on ``cpus`` only (None: anywhere)."""
    return None if cpus is None else (lambda: os.sched_setaffinity(0, cpus))


def start_uvicorn(app: str, log: Path, ready: str = "/healthz", cpus: set[int] | None = None,
                  **env: str) -> Uvicorn:
    """``uvicorn app`` on a free loopback port with ``env`` added to the environment (on
    ``cpus`` only, if given); returns once GET ``ready`` answers (its log goes to ``log``)."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", app, "--host", "127.0.0.1", "--port", str(port),
         "--log-level", "warning", "--no-access-log", "--timeout-graceful-shutdown", "5"],
        cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1", **env},
        stdout=log.open("wb"), stderr=subprocess.STDOUT, preexec_fn=pinned(cpus))
    server = Uvicorn(f"http://127.0.0.1:{port}", proc)

    def up() -> bool:
        if proc.poll() is not None:
            raise RuntimeError(f"{app} exited ({proc.returncode}):\n{log.read_text()[-4000:]}")
        try:
            return httpx.get(server.url + ready, timeout=1.0).status_code < 500
        except httpx.TransportError:
            return False

    try:
        wait_for(up, timeout=90.0, what=f"{app} on {server.url}")
    except BaseException:
        server.stop()
        raise
    return server


def start_service(log_dir: Path, cpus: set[int] | None = None, **env: str) -> Uvicorn:
    """``service.app:app`` with ``EVAP_*`` ``env`` (on ``cpus`` only, if given); Zenoh (unless
    ``EVAP_ZENOH=off``) listens on a free loopback port of its own."""
    endpoint = None
    if env.get("EVAP_ZENOH", "on") != "off":
        endpoint = env.setdefault("EVAP_ZENOH_LISTEN", f"tcp/127.0.0.1:{free_port()}")
    name = f"service-{free_port()}"
    # Snapshots on, as by default, but in a state file of its own: the default file in the
    # working directory would be shared by services run side by side, and kept across runs.
    env.setdefault("EVAP_STATE", f"sqlite:///{Path(log_dir).resolve() / name}.sqlite")
    server = start_uvicorn("service.app:app", log_dir / f"{name}.log", cpus=cpus, **env)
    server.zenoh_endpoint = endpoint
    return server


def service_env(backend: str, model: str, microbatch_ms: str = "2", threads: str = "1") -> dict:
    """A benchmarked service's settings (``benchmarks.load``'s, and both of a round's)."""
    return dict(EVAP_MODEL=model, EVAP_DEFAULT_BACKEND=backend, EVAP_MICROBATCH_MS=microbatch_ms,
                EVAP_THREADS=threads, EVAP_MAX_SESSIONS="512")
