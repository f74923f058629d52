"""A pytest plugin: each test's wall time and CPU time, the CPU of the processes it started
and waited for included, to find where the suite's time goes.

    python -m pytest -n 4 -p benchmarks.suite_cost
    python -m benchmarks.suite_cost [--top 15]    # the slowest, from the last run's files

Every test process writes ``runs/suite_cost/<worker>.json`` (the run's first process
removes the previous run's): ``[nodeid, wall_s, cpu_s,
children_cpu_s]`` per test. A child's CPU counts once it has been waited for (a server
stopped at the end of a module counts in that module's last test).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import pytest

OUT = Path(__file__).resolve().parent.parent / "runs" / "suite_cost"
_rows: list[tuple[str, float, float, float]] = []


def _cpu() -> tuple[float, float]:
    me = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, children.ru_utime + children.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    (cpu0, kids0), t0 = _cpu(), time.monotonic()
    yield
    cpu1, kids1 = _cpu()
    _rows.append((item.nodeid, time.monotonic() - t0, cpu1 - cpu0, kids1 - kids0))


def pytest_sessionstart(session):
    if "PYTEST_XDIST_WORKER" not in os.environ:  # the run's first process: no stale files
        for old in OUT.glob("*.json"):
            old.unlink()


def pytest_sessionfinish(session):
    if not _rows:
        return
    OUT.mkdir(parents=True, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    (OUT / f"{worker}.json").write_text(json.dumps(_rows))


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.suite_cost", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args()
    rows = [r for f in sorted(OUT.glob("*.json")) for r in json.loads(f.read_text())]
    if not rows:
        raise SystemExit(f"no rows in {OUT}: run `python -m pytest -p benchmarks.suite_cost`")
    print(json.dumps({
        "tests": len(rows), "wall_s": sum(r[1] for r in rows),
        "cpu_s": sum(r[2] for r in rows), "children_cpu_s": sum(r[3] for r in rows),
        "slowest": [{"test": r[0], "wall_s": round(r[1], 1), "cpu_s": round(r[2] + r[3], 1)}
                    for r in sorted(rows, key=lambda r: -r[1])[:args.top]]}, indent=1))


if __name__ == "__main__":
    main()
