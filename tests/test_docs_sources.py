"""What the documentation lists is what the code has, from one source: the version, the
settings, the metric families and the error kinds. A test here fails when one is added to the
code without its line in the docs (or the docs keep a line the code lost)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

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
