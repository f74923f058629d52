"""What the OPC UA tests share: a plant server in a thread the test drives, the bridge as a real
process, a service on a port that survives its restart, the reference estimates.

- :class:`ThreadedPlant`: :class:`clients.opcua.plant.PlantServer` (a real asyncua server on
  127.0.0.1) on its own event loop in a background thread, with the manual clock: the test
  calls ``advance()``, so it knows every sample the bridge can have taken, and can stop and
  start the server on the same port.
- :func:`start_service`: ``uvicorn service.app:app`` on a given loopback port (conftest's
  ``start_server`` picks a new port each time; a restarted service must keep its URL).
- :class:`BridgeProcess`: ``python -m clients.opcua_bridge MAP`` in a subprocess, its log kept.
- :func:`reconstruct` and :func:`post_direct`: the samples behind the estimates the plant
  received (from the plant's own record, by source timestamp) and what the service answers
  when the same samples are posted straight to it.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
from conftest import MISSING_MODEL, ROOT, Server

from benchmarks.harness import stop_process, wait_for
from clients.opcua.plant import PlantServer

SHIPPED_MODEL = ROOT / "models" / "meta_filter.pt"


class ThreadedPlant:
    """A :class:`PlantServer` on an event loop of its own thread; sync methods for tests."""

    def __init__(self, **kw):
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.srv: PlantServer = self.call(self._make(kw))

    async def _make(self, kw) -> PlantServer:
        return PlantServer(**kw)

    def call(self, coro, timeout: float = 60.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def start(self) -> None:
        self.call(self.srv.start())

    def stop(self) -> None:
        self.call(self.srv.stop())

    def advance(self, steps: int = 1) -> int:
        return self.call(self.srv.advance(steps))

    def set_status(self, i: int, name: str, status: int | None) -> None:
        self.loop.call_soon_threadsafe(self.srv.set_status, i, name, status)

    def _on_loop(self, fn):
        async def run():
            return fn()
        return self.call(run())

    def estimates(self, i: int) -> list[dict]:
        return self._on_loop(lambda: [dict(w) for w in self.srv.estimates(i)])

    def writes(self, i: int) -> list[dict]:
        return self._on_loop(lambda: [dict(w) for w in self.srv.writes[i]])

    def status(self, i: int) -> dict | None:
        """The last status JSON the bridge wrote for plant ``i``."""
        for w in reversed(self.writes(i)):
            if w.get("status"):
                return json.loads(w["status"])
        return None

    def last_time(self) -> float:
        return self._on_loop(lambda: self.srv._last_time)

    def step_at(self, i: int, t: float):
        return self._on_loop(lambda: self.srv.step_at(i, t))

    def close(self) -> None:
        try:
            self.stop()
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(10)


def start_service(port: int, log: Path, **env: str) -> Server:
    """``uvicorn service.app:app`` on 127.0.0.1:``port`` (EKF backends unless ``EVAP_MODEL``
    is given, Zenoh off); returns once /healthz answers."""
    full = {"EVAP_MODEL": MISSING_MODEL, "EVAP_DEFAULT_BACKEND": "ekf", "EVAP_ZENOH": "off",
            **env}
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1",
         "--port", str(port), "--log-level", "warning", "--no-access-log",
         "--timeout-graceful-shutdown", "5"],
        cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1", **full},
        stdout=log.open("ab"), stderr=subprocess.STDOUT)
    server = Server(f"http://127.0.0.1:{port}", None, proc, log)

    def up() -> bool:
        if proc.poll() is not None:
            raise AssertionError(f"service exited ({proc.returncode}):\n{server.log()}")
        try:
            return httpx.get(server.url + "/healthz", timeout=1.0).status_code == 200
        except httpx.TransportError:
            return False

    wait_for(up, timeout=90.0, what="the service's /healthz")
    return server


@dataclass
class BridgeProcess:
    proc: subprocess.Popen
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self) -> int:
        stop_process(self.proc, 30.0)
        return self.proc.returncode


def start_bridge(map_path: Path, log: Path, **env: str) -> BridgeProcess:
    proc = subprocess.Popen(
        [sys.executable, "-m", "clients.opcua_bridge", str(map_path), "--report-s", "3600",
         "--drain-s", "2"],
        cwd=ROOT, env={**os.environ, **env}, stdout=log.open("wb"), stderr=subprocess.STDOUT)
    return BridgeProcess(proc, log)


def plant_table(plant: ThreadedPlant, i: int, session: str, backend: str | None,
                f200_scale: float = 1.0, extra: str = "") -> str:
    """A [[plant]] table mapping every node of plant ``i`` of ``plant``, of its class (with
    ``f200_scale`` on the evaporator's F200)."""
    n, pc = plant.srv.node_id, plant.srv.cls

    def nodes(names):
        return ", ".join(f'"{n(i, name)}"' if name != "F200" or f200_scale == 1.0 else
                         f'{{node = "{n(i, name)}", scale = {f200_scale!r}}}' for name in names)

    return "\n".join([
        "[[plant]]", f'session = "{session}"', f'plant = "{pc.name}"',
        *([f'backend = "{backend}"'] if backend else []),
        f"u = [{nodes(pc.input_names)}]", f"y = [{nodes(pc.output_names)}]",
        f"x_hat = [{nodes(x + '_hat' for x in pc.state_names)}]",
        f"x_std = [{nodes(x + '_std' for x in pc.state_names)}]",
        *(f'{name} = "{n(i, name)}"' for name in ("in_support", "k", "status", "gaps")),
        extra, ""])


def bridge_table(server_url: str, service_url: str, period_s: float = 0.2,
                 stale_s: float = 60.0, extra: str = "") -> str:
    return "\n".join(["[bridge]", f'server = "{server_url.rstrip("/")}"',
                      f"period_s = {period_s}", f"stale_s = {stale_s}",
                      f'service = "{service_url}"', "reconnect_min_s = 0.2",
                      "reconnect_max_s = 1.0", extra, ""])


def wait_estimate_of(plant: ThreadedPlant, i: int, t: float, timeout: float = 60.0) -> dict:
    """Wait until plant ``i`` received an estimate of the sample taken at ``t``."""
    def found():
        return next((w for w in plant.estimates(i)
                     if w.get("source_time") and abs(w["source_time"] - t) < 5e-4), None)
    return wait_for(found, timeout, f"an estimate of plant {i}'s sample at {t}")


def wait_bridge_up(plant: ThreadedPlant, plants: tuple[int, ...] = (0,),
                   timeout: float = 60.0) -> None:
    """Wait until the bridge has written something (a status at least) to every plant."""
    wait_for(lambda: all(plant.writes(i) for i in plants), timeout, "the bridge's first write")


def drive(plant: ThreadedPlant, steps: int, plants: tuple[int, ...] = (0,)) -> None:
    """Advance the plant ``steps`` samples, each once the bridge has answered it for every
    plant in ``plants`` (so every sample is taken at least once)."""
    for _ in range(steps):
        plant.advance()
        t = plant.last_time()
        for i in plants:
            wait_estimate_of(plant, i, t)


def reconstruct(plant: ThreadedPlant, i: int, writes: list[dict]):
    """``U`` (n, nu), ``Y`` (n, ny) of the samples behind ``writes`` (estimates written to
    plant ``i``), from the plant's own record of each sample (in the class's units, whatever
    unit its F200 node uses), found by the estimate's source timestamp."""
    U, Y = [], []
    for w in writes:
        step = plant.step_at(i, w["source_time"])
        assert step is not None, f"no sample of plant {i} at {w['source_time']}"
        _, u, y, _ = step
        U.append(u)
        Y.append(y)
    return np.array(U), np.array(Y)


def post_direct(url: str, backend: str, U: np.ndarray, Y: np.ndarray,
                session: str = "direct", plant: str | None = None) -> list[dict]:
    """The same samples straight to the service, one request each (as the bridge sends them
    when it is not behind): the estimates it answers. ``plant``: the session's class (None:
    the service's default)."""
    body = {"backend": backend, "session_id": session, **({"plant": plant} if plant else {})}
    with httpx.Client(base_url=url, timeout=60.0) as http:
        r = http.post("/sessions", json=body)
        assert r.status_code == 201, r.text
        out = []
        for u, y in zip(U, Y, strict=True):
            r = http.post(f"/sessions/{session}/samples",
                          json={"u": [float(v) for v in u], "y": [float(v) for v in y]})
            assert r.status_code == 200, r.text
            out.append(r.json())
        http.delete(f"/sessions/{session}")
    return out


def session_k(url: str, session: str) -> int | None:
    r = httpx.get(f"{url}/sessions/{session}", timeout=10.0)
    return r.json()["k"] if r.status_code == 200 else None


class CuttingProxy:
    """A TCP proxy on 127.0.0.1 in front of ``target_port``. After :meth:`cut`, the next
    bytes the target sends back (an answer: the request reached the service and was applied)
    are swallowed and both connections closed: the client never learns the outcome."""

    def __init__(self, target_port: int):
        self.target_port, self.cuts = target_port, 0
        self._armed = threading.Event()
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, daemon=True).start()
        self.server = asyncio.run_coroutine_threadsafe(
            asyncio.start_server(self._handle, "127.0.0.1", 0), self.loop).result(10)
        self.url = f"http://127.0.0.1:{self.server.sockets[0].getsockname()[1]}"

    def cut(self) -> None:
        self._armed.set()

    async def _handle(self, reader, writer) -> None:
        up_r, up_w = await asyncio.open_connection("127.0.0.1", self.target_port)

        async def pipe(src, dst, answers: bool) -> None:
            try:
                while data := await src.read(65536):
                    if answers and self._armed.is_set():
                        self._armed.clear()
                        self.cuts += 1
                        break
                    dst.write(data)
                    await dst.drain()
            except ConnectionError:
                pass
            finally:
                for w in (writer, up_w):
                    w.close()

        await asyncio.gather(pipe(reader, up_w, False), pipe(up_r, writer, True))

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.server.close)
        self.loop.call_soon_threadsafe(self.loop.stop)


def quiesce(plant: ThreadedPlant, plants: tuple[int, ...] = (0,), timeout: float = 60.0):
    """Stop the samples (a Bad measurement: every tick a gap) and wait until nothing is in
    flight: each plant's status says a gap, nothing buffered, every sample answered and
    written. Then the bridge can stop with nothing left to send, and the last status's
    counters are final."""
    from asyncua import ua

    measured = plant.srv.cls.output_names[0]  # the evaporator's P2
    for i in plants:
        plant.set_status(i, measured, ua.StatusCodes.BadNoCommunication)
    plant.advance()

    def quiet(i):
        n = len(plant.estimates(i))
        s = plant.status(i)
        return (s and s["state"] == "gap" and s["buffered"] == 0 and s["samples"] ==
                s["answered"] + s["unanswered"] + s["refused"] == s["written"] + s[
                    "unanswered"] + s["refused"] and n == s["written"])

    wait_for(lambda: all(quiet(i) for i in plants), timeout, "the bridge to go quiet")
