"""The README's dashboard screenshot: a replayed test set on the shipped model, as the page
shows it.

    python docs/screenshot_dashboard.py [--out docs/figures/dashboard_session.png]

Starts ``uvicorn service.app:app`` on a free loopback port (Zenoh off), writes a one-instance
test set (``python -m training.dataset --n 1 --T 300 --seed 5``), replays it into a
``meta_filter`` session with ``python -m clients.replay --keep``, and photographs
``/dashboard/sessions/<id>`` in headless Chromium (Debian's ``/usr/bin/chromium``, driven by
Playwright; no browser is downloaded).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(*args: str) -> str:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "docs" / "figures" / "dashboard_session.png"))
    a = ap.parse_args()
    from playwright.sync_api import sync_playwright

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1", "--port",
         str(port), "--log-level", "warning"], cwd=ROOT,
        env={**os.environ, "EVAP_ZENOH": "off", "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or server.poll() is not None:
                raise SystemExit("the service did not become ready")
            time.sleep(0.2)
        with tempfile.TemporaryDirectory() as tmp:
            test_set = Path(tmp) / "test.npz"
            run("training.dataset", "--n", "1", "--T", "300", "--seed", "5", "--out",
                str(test_set))
            out = run("clients.replay", "--test-set", str(test_set), "--url", url,
                      "--backend", "meta_filter", "--keep", "--every", "300")
        summary = json.loads(out.strip().splitlines()[-1])
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=[
                "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                "--disable-background-networking", "--disable-component-update"])
            page = browser.new_page(viewport={"width": 1100, "height": 900})
            page.goto(summary["dashboard"])
            page.wait_for_function("document.getElementById('plot-x2').dataset.lastK === '299'")
            page.screenshot(path=a.out)
            browser.close()
        print(json.dumps({"out": a.out, "session": summary["session_id"],
                          "rmse": summary["rmse"]}))
    finally:
        server.terminate()
        server.wait(30)


if __name__ == "__main__":
    main()
