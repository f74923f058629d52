"""What the documentation lists is what the code has, from one source: the version, the
settings, the metric families and the error kinds. A test here fails when one is added to the
code without its line in the docs (or the docs keep a line the code lost). And the pages are
the product's own: every link stays in the repository and finds its heading, and no page
cites how the work was done instead of what the product does."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

import service

ROOT = Path(__file__).resolve().parent.parent


def test_one_version_in_pyproject_the_package_and_the_changelog():
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert service.__version__ == declared
    first = re.search(r"^## (\S+)", (ROOT / "CHANGELOG.md").read_text(), re.M)
    assert first and first[1] == declared, "CHANGELOG.md's newest entry is not this version"


def test_the_openapi_document_reports_the_version():
    from service.app import create_app

    assert create_app().openapi()["info"]["version"] == service.__version__


def _table(page: str, heading: str) -> list[list[str]]:
    """The rows (cells, stripped) of the first table under ``heading`` in docs/``page``."""
    text = (ROOT / "docs" / page).read_text()
    start = text.index(f"\n{heading}\n")
    end = text.find("\n## ", start + 1)
    rows = []
    for line in text[start:end if end > 0 else None].splitlines():
        if line.startswith("|") and not re.match(r"^\|[-| ]+\|$", line):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows[1:]  # without the header


def _ticked(cell: str) -> list[str]:
    return re.findall(r"`([^`]+)`", cell)


# Environment variables the service reads that are not Settings fields, and who reads them.
NOT_SETTINGS = {"EVAP_JIT_CACHE": "filters/casadi_model.py (the EKFs' compiled steps)"}


def test_every_setting_has_its_row_and_every_row_is_a_setting():
    from service.settings import Settings

    table = _table("service.md", "## Settings (environment variables)")
    rows = {_ticked(r[0])[0]: r for r in table}
    fields = {f"EVAP_{name.upper()}": f for name, f in Settings.model_fields.items()}
    missing = sorted(fields.keys() - rows.keys())
    assert not missing, f"settings without their row in docs/service.md: {missing}"
    extra = sorted(rows.keys() - fields.keys() - NOT_SETTINGS.keys())
    assert not extra, f"rows of docs/service.md that are no setting: {extra} (or name them in " \
        "NOT_SETTINGS, saying who reads them)"
    for var, f in fields.items():  # a plain default is the one the row gives
        d, cell = f.default, _ticked(rows[var][1])
        if isinstance(d, bool):
            assert cell[:1] == ["on" if d else "off"], (var, d, rows[var][1])
        elif isinstance(d, int | float):
            assert cell and float(cell[0]) == d, (var, d, rows[var][1])
        elif isinstance(d, str) and d:
            assert cell[:1] == [d], (var, d, rows[var][1])


def test_every_metric_family_is_documented_with_its_type_and_labels():
    from prometheus_client.metrics import MetricWrapperBase

    from service.core.metrics import Metrics

    exposed = {}
    for metric in vars(Metrics()).values():
        if isinstance(metric, MetricWrapperBase):
            suffix = "_total" if metric._type == "counter" else ""
            exposed[metric._name + suffix] = (metric._type, set(metric._labelnames))
    rows = {_ticked(r[0])[0]: (r[1], set(_ticked(r[2])))
            for r in _table("service.md", "## Metrics (`/metrics`)")}
    assert exposed.keys() - rows.keys() == set(), "metrics without their row in docs/service.md"
    assert rows.keys() - exposed.keys() == set(), "rows of docs/service.md no metric has"
    assert {k: rows[k] for k in exposed} == exposed


def _error_classes() -> list[type]:
    """Every EvapError subclass anywhere under service/ (each module imported)."""
    import importlib
    import pkgutil

    from service.core.errors import EvapError

    for mod in pkgutil.walk_packages(service.__path__, "service."):
        importlib.import_module(mod.name)
    found, todo = [], [EvapError]
    while todo:
        cls = todo.pop()
        found.append(cls)
        todo.extend(cls.__subclasses__())
    return found


def test_every_error_kind_is_in_the_errors_table_with_its_status():
    rows = _table("service.md", "## Errors")
    statuses = {kind: r[0] for r in rows for kind in _ticked(r[1])}
    classes = _error_classes()
    assert len(classes) > 20  # the walk found the modules' classes, not the base alone
    missing = sorted({c.kind for c in classes} - statuses.keys())
    assert not missing, f"error kinds without their row in docs/service.md's Errors: {missing}"
    for c in classes:
        assert str(c.status) in statuses[c.kind].split(", "), (c.__name__, c.status, c.kind)


PAGES = sorted([ROOT / "README.md", ROOT / "CHANGELOG.md", *(ROOT / "docs").glob("*.md")])
# Pages whose owners have still to replace their "SPEC n" citations by links into
# docs/contract.md: drop a page from here when it does.
CITING_SPEC: set[str] = set()


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation out, spaces to '-'."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_link_stays_in_the_repository_and_finds_its_heading(page):
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)  # code blocks hold no links
    bad = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if re.match(r"[a-z]+:", path) or not dest.is_relative_to(ROOT) or not dest.exists():
            bad.append(target)
        elif anchor and dest.suffix == ".md":
            headings = re.findall(r"^#+ (.+)$", dest.read_text(), re.M)
            if anchor not in {_slug(h) for h in headings}:
                bad.append(target)
    assert not bad, f"links of {page.name} that leave the repository or find nothing: {bad}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_the_docs_say_what_the_product_does_not_how_it_was_made(page):
    text = page.read_text()
    hits = re.findall(r"(?i).{0,30}(?:session [0-9]+|issue [0-9]+|\bagents?\b|the lend|scratch)"
                      r".{0,30}", text)
    assert not hits, hits
    if str(page.relative_to(ROOT)) not in CITING_SPEC:
        cites = re.findall(r".{0,30}\bSPEC\b.{0,30}", text)
        assert not cites, f"link docs/contract.md (or the page that says it) instead: {cites}"
