"""Oversized request bodies against a running service: how fast they are refused, what the
other clients see meanwhile, and the memory they leave behind (JSON).

    python -m benchmarks.bodies --mb 41 --parallel 16 --json bodies.json

One EKF service (``uvicorn service.app:app`` on loopback, the default settings: the SQLite
state store on, ``EVAP_MAX_BODY_BYTES`` 1 MiB). Then, each leg with a concurrent ordinary
client posting one sample a request to a session of its own and one polling ``/healthz``:

- ``baseline``: no oversized request; the ordinary stream's latency p50/p99.
- ``announced``: one ``POST /sessions/{id}/samples`` announcing ``--mb`` MB with
  ``Content-Length`` and sending all of it: time to the 413, ``/healthz``'s worst latency.
- ``chunked``: the same without ``Content-Length`` (``Transfer-Encoding: chunked``).
- ``parallel``: ``--parallel`` such chunked requests at once.

Each leg reports the server's resident memory (``VmRSS``) before, at its peak and 2 s after.
Timings on a shared machine say what the machine gave this run; the JSON names the processor
and the load average.
"""

from __future__ import annotations

import argparse
import os
import platform
import socket
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from benchmarks.harness import emit, start_service

SAMPLE = b'{"u": [191.713, 215.888], "y": [49.743]}'


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def processor() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.partition(":")[2].strip()
    return platform.processor()


def oversized(url: str, sid: str, mb: float, chunked: bool) -> dict:
    """Send an oversized body (all of it, as a client that does not listen would); the time
    to the answer's status line and the status."""
    host, port = url.removeprefix("http://").split(":")
    size = int(mb * 1e6)
    head = [f"POST /sessions/{sid}/samples HTTP/1.1", "Host: 127.0.0.1",
            "Content-Type: application/json"]
    head.append("Transfer-Encoding: chunked" if chunked else f"Content-Length: {size}")
    block = b'{"samples": [' + b", ".join([SAMPLE] * 1600)  # about 64 kB of samples
    t0 = time.perf_counter()
    answer: dict = {}
    with socket.create_connection((host, int(port)), timeout=60.0) as s:
        s.sendall(("\r\n".join(head) + "\r\n\r\n").encode())

        def read() -> None:
            data = b""
            try:
                while b"\r\n" not in data:
                    chunk = s.recv(65536)
                    if not chunk:
                        break
                    data += chunk
            except OSError:
                pass
            answer["s"] = time.perf_counter() - t0
            answer["status"] = int(data.split()[1]) if data.startswith(b"HTTP/") else None

        reader = threading.Thread(target=read)
        reader.start()
        sent = 0
        try:
            while sent < size and "s" not in answer:
                piece = block[: min(len(block), size - sent)]
                s.sendall(b"%x\r\n%s\r\n" % (len(piece), piece) if chunked else piece)
                sent += len(piece)
        except OSError:  # the service closed the connection: the rest is never read
            pass
        reader.join(30.0)
    return {"status": answer.get("status"), "answer_s": answer.get("s"), "sent_mb": sent / 1e6}


class Background:
    """An ordinary client streaming samples and a poller of /healthz, until stopped."""

    def __init__(self, url: str, sid: str):
        self.url, self.sid = url, sid
        self.sample_ms: list[float] = []
        self.health_ms: list[float] = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._samples),
                         threading.Thread(target=self._health)]

    def __enter__(self) -> Background:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        for t in self._threads:
            t.join()

    def _samples(self) -> None:
        with httpx.Client(base_url=self.url, timeout=30.0) as http:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                http.post(f"/sessions/{self.sid}/samples", content=SAMPLE,
                          headers={"Content-Type": "application/json"})
                self.sample_ms.append((time.perf_counter() - t0) * 1e3)
                time.sleep(0.005)

    def _health(self) -> None:
        with httpx.Client(base_url=self.url, timeout=30.0) as http:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                http.get("/healthz")
                self.health_ms.append((time.perf_counter() - t0) * 1e3)
                time.sleep(0.01)

    def summary(self) -> dict:
        s, h = np.array(self.sample_ms), np.array(self.health_ms)
        return {"samples": len(s), "sample_p50_ms": float(np.percentile(s, 50)),
                "sample_p99_ms": float(np.percentile(s, 99)),
                "healthz_max_ms": float(h.max()), "healthz_n": len(h)}


def leg(server, name: str, work, seconds: float) -> dict:
    pid = server.proc.pid
    with httpx.Client(base_url=server.url, timeout=30.0) as http:
        sid = http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
        target = http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
    before, peak = rss_mb(pid), 0.0
    stop = threading.Event()

    def watch() -> None:
        nonlocal peak
        while not stop.is_set():
            peak = max(peak, rss_mb(pid))
            time.sleep(0.01)

    watcher = threading.Thread(target=watch)
    watcher.start()
    with Background(server.url, sid) as bg:
        time.sleep(0.5)
        results = work(server.url, target) if work else []
        time.sleep(max(0.0, seconds - 0.5))
    stop.set()
    watcher.join()
    time.sleep(2.0)
    return {"leg": name, "requests": results, **bg.summary(), "rss_before_mb": before,
            "rss_peak_mb": peak, "rss_after_mb": rss_mb(pid)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bodies", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mb", type=float, default=41.0, help="size of each oversized body [MB]")
    ap.add_argument("--parallel", type=int, default=16, help="oversized requests at once")
    ap.add_argument("--seconds", type=float, default=4.0, help="length of each leg [s]")
    ap.add_argument("--json", help="also write the JSON here")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="evap-bodies-"))
    server = start_service(tmp, EVAP_ZENOH="off", EVAP_DEFAULT_BACKEND="ekf")
    try:
        legs = [leg(server, "baseline", None, args.seconds),
                leg(server, "announced", lambda u, s: [oversized(u, s, args.mb, False)],
                    args.seconds),
                leg(server, "chunked", lambda u, s: [oversized(u, s, args.mb, True)],
                    args.seconds)]

        def many(url: str, sid: str) -> list[dict]:
            out: list[dict] = [{}] * args.parallel
            ts = [threading.Thread(target=lambda i=i: out.__setitem__(
                i, oversized(url, sid, args.mb, True))) for i in range(args.parallel)]
            for t in ts:
                t.start()
            for t in ts:
                t.join()
            return out

        legs.append(leg(server, "parallel", many, args.seconds))
    finally:
        server.stop()
    base = legs[0]["sample_p99_ms"]
    report = {"benchmark": "bodies", "processor": processor(), "cpus": os.cpu_count(),
              "load_avg": os.getloadavg(), "mb": args.mb, "parallel": args.parallel,
              "legs": legs,
              "sample_p99_over_baseline": {lg["leg"]: lg["sample_p99_ms"] / base
                                           for lg in legs[1:]}}
    emit(report, args.json)
    return report


if __name__ == "__main__":
    main()
