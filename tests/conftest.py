"""Shared fixtures: a real uvicorn serving ``service.app:app`` on 127.0.0.1, Zenoh peers on
loopback (explicit tcp/127.0.0.1 endpoints, multicast scouting off), seeded experiments."""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

# One torch (OpenMP) thread in the test processes and every process they start: the tests
# run in several processes on few cores, and OpenMP threads that spin-wait for work on a
# busy core multiplied the suite's torch-heavy tests' CPU time by 3.5 (tests/test_meta_stream.py
# and tests/test_state_core.py with -n 4: 203 CPU-s against 57). Before torch is imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")
# The CA certificates from the system's hashed directory, read when a TLS peer is verified,
# rather than from a bundle file parsed whole by every httpx client: httpx builds an SSL
# context per client (its top-level functions are one each), and the polls that wait for a
# server's start make dozens. `python -m benchmarks.http_client_cost`: 29 ms of CPU a client
# with the bundle, 0.8 ms without; 0.68 CPU-s spent waiting for an EKF server's start, 0.06
# without. The same certificates either way (Debian's ca-certificates writes both); none of
# the tests' peers uses TLS.
if os.path.isdir("/etc/ssl/certs"):
    os.environ.pop("SSL_CERT_FILE", None)
    os.environ["SSL_CERT_DIR"] = "/etc/ssl/certs"

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from benchmarks.harness import free_port, stop_process, wait_for  # noqa: F401 (tests import them from here)

ROOT = Path(__file__).resolve().parent.parent
# Apps built in the test process keep no state file in the working directory; servers get a
# temporary one each (start_server) unless a test names its own.
os.environ.setdefault("EVAP_STATE", "off")
MISSING_MODEL = "/nonexistent/meta_filter.pt"  # EKF-only servers start fast without a model
# ... and without the other classes' models: an empty models directory (EVAP_MODELS) unless a
# test names one. Loading the shipped quadruple-tank model imports torch and freezes the model
# in every server, which more than doubled a start's CPU time (5.5 s against 2.2 s); the tests
# of that model give its path.
if "EVAP_MODELS" not in os.environ:
    os.environ["EVAP_MODELS"] = tempfile.mkdtemp(prefix="evap-no-models-")
    atexit.register(os.rmdir, os.environ["EVAP_MODELS"])
# A tiny model exported before the strided cache layout (the cache was (layer, slot, position,
# key|value, head, d_head), gathered at every step) and before the bfloat16 cache: such files
# must keep working.
CACHE_V1 = ROOT / "tests" / "data" / "tiny_cache_v1.pt"


@dataclass
class Server:
    url: str
    zenoh_endpoint: str | None
    proc: subprocess.Popen
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self, timeout: float = 30.0) -> int:
        stop_process(self.proc, timeout)  # SIGINT, graceful: runs the lifespan shutdown
        return self.proc.returncode


def start_server(log_dir: Path, wrap: list[str] | None = None,
                 uvicorn_args: list[str] | None = None, **env: str) -> Server:
    """``uvicorn service.app:app`` in a subprocess on a free port, with ``EVAP_*`` ``env``.

    Zenoh listens on its own free loopback port unless ``EVAP_ZENOH=off``. Waits for /healthz.
    ``wrap``: a command the server's command line is appended to (e.g. ``unshare -m ...``);
    ``uvicorn_args``: more arguments of uvicorn (e.g. ``--log-config FILE``).
    """
    port = free_port()
    full = {"EVAP_MODEL": MISSING_MODEL, "EVAP_DEFAULT_BACKEND": "ekf",
            "EVAP_STATE": f"sqlite:///{log_dir / f'state-{port}.sqlite'}", **env}
    zenoh_endpoint = None
    if full.get("EVAP_ZENOH", "on") != "off":
        zenoh_endpoint = full.setdefault("EVAP_ZENOH_LISTEN", f"tcp/127.0.0.1:{free_port()}")
    log_path = log_dir / f"uvicorn-{port}.log"
    proc = subprocess.Popen(
        [*(wrap or []), sys.executable, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1",
         "--port", str(port), "--log-level", "warning", "--no-access-log",
         "--timeout-graceful-shutdown", "5",  # an open event stream must not hold shutdown
         *(uvicorn_args or [])],
        cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1", **full},
        stdout=log_path.open("wb"), stderr=subprocess.STDOUT)
    server = Server(f"http://127.0.0.1:{port}", zenoh_endpoint, proc, log_path)

    def up() -> bool:
        if proc.poll() is not None:
            raise AssertionError(f"server exited ({proc.returncode}):\n{server.log()}")
        try:
            return httpx.get(server.url + "/healthz", timeout=1.0).status_code == 200
        except httpx.TransportError:
            return False

    try:
        wait_for(up, timeout=90.0, what="the server's /healthz")
    except BaseException:
        server.stop()
        raise
    return server


@pytest.fixture(scope="module")
def serve(tmp_path_factory) -> Iterator[Callable[..., Server]]:
    """Factory: ``serve(EVAP_X="...")`` starts a server; all are stopped after the module."""
    servers: list[Server] = []
    log_dir = tmp_path_factory.mktemp("servers")

    def _serve(**env: str) -> Server:
        servers.append(start_server(log_dir, **env))
        return servers[-1]

    yield _serve
    for s in servers:
        s.stop()


@pytest.fixture(scope="module")
def ekf_server(serve) -> Server:
    """A server with the EKF backends only (no model), Zenoh off, small batch limit."""
    return serve(EVAP_ZENOH="off", EVAP_MAX_BATCH_SAMPLES="50")


def zenoh_config(connect: list[str], listen: list[str] | None = None):
    """A peer config on loopback: explicit endpoints, multicast scouting off."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps(listen or []))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def experiments(n: int, T: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` seeded instances of the class, T samples each, as float64 numpy arrays."""
    from training.simulate import sample_instances

    data = sample_instances(n, T, torch.Generator().manual_seed(seed))
    return {k: v.numpy() for k, v in data.items() if isinstance(v, torch.Tensor)}


def reference_estimates(backend: str, params: np.ndarray | None, u: np.ndarray,
                        y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x_hat, x_std (T, 2) of ``backend`` run directly on one experiment (no service), through
    ``training.evaluate.run_backend`` (the evaluation harness's streaming loop)."""
    from filters.ekf import EKF, AugmentedEKF
    from training.evaluate import run_backend

    cls = {"ekf": EKF, "ekf_augmented": AugmentedEKF}[backend]
    # params: see make; x: only its shape is read (the state's length)
    data = {"u": u[None], "y": y[None], "params": np.zeros((1, 19)),
            "x": np.zeros((1, len(u), 2))}
    run = run_backend(backend, lambda _: cls(params), data, progress=False)
    return run.x_hat[0], run.x_std[0]


def metric(text: str, sample: str) -> float:
    """The value of one Prometheus sample (``'name{label="v"}'``) in /metrics text; 0 if absent."""
    for line in text.splitlines():
        if line.startswith(sample + " "):
            return float(line.rpartition(" ")[2])
    return 0.0


def sample_publisher(session, key: str):
    """A plant's publisher of samples: blocking congestion control, reliable. With Zenoh's
    default (drop), a message that cannot be queued within a millisecond (the service's
    Zenoh thread busy) is dropped, and a test counting estimates would miss one."""
    import zenoh

    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


@contextlib.contextmanager
def zenoh_peer(server: Server, key: str = "evap/*/x_hat"):
    """A Zenoh peer connected to ``server`` with everything on ``key`` queued as ``(key, JSON)``;
    entered once the service knows its subscriber (the service drops what it publishes before
    that): an estimate of a probe EKF session, fed over HTTP, came through."""
    import queue

    import zenoh

    with zenoh.open(zenoh_config([server.zenoh_endpoint])) as session:
        inbox: queue.Queue = queue.Queue()
        sub = session.declare_subscriber(
            key, lambda s: inbox.put((str(s.key_expr), json.loads(s.payload.to_bytes()))))
        with httpx.Client(base_url=server.url, timeout=30.0) as http:
            probe = http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]

            def arrived() -> bool:
                http.post(f"/sessions/{probe}/samples", json={"u": [191.7, 215.9], "y": [49.7]})
                time.sleep(0.1)
                return not inbox.empty()

            wait_for(arrived, timeout=30.0, what="the service to see our subscriber")
            http.delete(f"/sessions/{probe}")
            while not inbox.empty():
                inbox.get()
        try:
            yield session, inbox
        finally:
            sub.undeclare()


def take(q, n: int, accept: Callable[[object], bool], timeout: float = 60.0,
         what: str = "items") -> list:
    """The next ``n`` items of queue ``q`` that ``accept`` takes (the others are dropped)."""
    import queue

    out, deadline = [], time.monotonic() + timeout
    while len(out) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"got {len(out)} of {n} {what}")
        try:
            item = q.get(timeout=min(left, 0.5))
        except queue.Empty:
            continue
        if accept(item):
            out.append(item)
    return out


def messages_on(inbox, key: str, n: int, timeout: float = 60.0) -> list[dict]:
    """The next ``n`` messages of a :func:`zenoh_peer` inbox on ``key`` (others skipped)."""
    got = take(inbox, n, lambda item: item[0] == key, timeout, f"messages on {key}")
    return [msg for _, msg in got]
