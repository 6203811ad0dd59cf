"""Packaging guards: every source folder installs under the dynest.* namespace."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOP_FOLDERS = ("companion", "identification", "filters", "tools")


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_package_folder_is_listed():
    """A new subpackage that is not listed in pyproject.toml would be missing from a wheel."""
    listed = set(_pyproject()["tool"]["setuptools"]["packages"])
    found = set()
    for top in TOP_FOLDERS:
        for init in (ROOT / top).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT)
            found.add("dynest." + ".".join(rel.parts))
    assert found == listed


def test_top_folders_map_into_the_namespace():
    mapping = _pyproject()["tool"]["setuptools"]["package-dir"]
    assert mapping == {f"dynest.{t}": t for t in TOP_FOLDERS}


def test_console_script():
    assert _pyproject()["project"]["scripts"] == {"dynest": "dynest.tools.cli:main"}
