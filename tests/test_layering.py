"""The house's rules: which package may import which (each package's docstring says it).

Read from the code's own imports (every ``import`` statement, also those inside functions
and under ``TYPE_CHECKING``), so a new import that crosses a rule fails here, naming the
file and what it imported.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROJECT = ("plants", "filters", "training", "service", "clients", "benchmarks")

# A part is a top-level package, or a package or module of service/. Each may import
# itself and the parts named here; nothing else of the project.
MAY_IMPORT: dict[str, set[str]] = {
    "plants": set(),
    # ``python -m plants check``: a class is usable if it simulates and its EKF runs
    "plants.__main__": {"plants", "filters", "training"},
    "filters": {"plants"},
    "training": {"plants", "filters"},
    "service": set(),  # the package itself: its version only
    "service.settings": set(),
    "service.logs": set(),  # logging of the evap.* loggers, the standard library only
    "service.core": {"plants", "filters", "service.settings"},
    "service.access": {"service.core"},
    "service.wire": {"filters", "service.core", "service.settings"},
    "service.state": {"service.core"},
    "service.http": {"filters", "service.core", "service.wire", "service.access",
                     "service.settings"},
    "service.zenoh": {"filters", "service.core", "service.wire", "service.access",
                      "service.settings"},
    "service.cluster": {"service.core", "service.wire", "service.access", "service.settings",
                        "service.state", "service.http", "service.zenoh"},
    "service.lifecycle": {"service.core", "service.settings", "service.zenoh"},
    # the composition root and the two commands of SPEC 7 and 9
    "service.app": {"service", "service.*"},
    "service.keys": {"service.access"},
    "service.router": {"service.cluster", "service.zenoh", "service.logs"},
    # the clients reach the service over its transports; Zenoh configs are built in one place
    "clients": {"plants", "filters", "training", "service.zenoh", "service.settings"},
    "benchmarks": {"plants", "filters", "training", "clients", "service.*"},
}


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _part(module: str) -> str:
    if module.endswith(".__main__"):  # a package's command is an entry point of its own
        return module
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "service" and len(parts) > 1 else parts[0]


def imports_of(path: Path) -> set[str]:
    """The project modules ``path`` imports (relative imports resolved)."""
    package = _module(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
            found.add(base)
    return {m for m in found if m.split(".")[0] in PROJECT}


def _allowed(part: str, target: str) -> bool:
    if target == part:
        return True
    rules = MAY_IMPORT[part]
    return target in rules or ("service.*" in rules and target.startswith("service."))


SOURCES = sorted(p for top in PROJECT for p in (ROOT / top).rglob("*.py"))


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_each_file_imports_only_what_its_package_may(path):
    part = _part(_module(path))
    assert part in MAY_IMPORT, f"{part} has no rule in MAY_IMPORT: add one"
    bad = sorted(m for m in imports_of(path) if not _allowed(part, _part(m)))
    assert not bad, f"{path.relative_to(ROOT)} ({part}) may not import {bad}"


def test_a_broken_rule_is_caught(tmp_path, monkeypatch):
    # the check itself: a core module importing the cluster is found
    fake = ROOT / "service" / "core" / "sessions.py"
    text = fake.read_text() + "\nfrom service.cluster.ownership import owner\n"
    path = tmp_path / "service" / "core" / "sessions.py"
    path.parent.mkdir(parents=True)
    path.write_text(text)
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    part = _part(_module(path))
    assert part == "service.core"
    assert [m for m in imports_of(path) if not _allowed(part, _part(m))] == \
        ["service.cluster.ownership"]


def test_placement_is_a_protocol_of_the_standard_library_only():
    # the cluster answers it for the core: it must not pull anything in (docs/cluster.md)
    path = ROOT / "service" / "core" / "placement.py"
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    assert names <= {"__future__", "typing"}, names
