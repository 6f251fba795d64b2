"""pyproject's dependency ranges are bounded on both sides, and the environment the tests run in (the versions
they were tested with) lies inside every range."""
from __future__ import annotations

import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def _requirements() -> list[Requirement]:
    project = tomllib.loads(PYPROJECT.read_text())["project"]
    reqs = [*project["dependencies"], *(r for extra in project["optional-dependencies"].values() for r in extra)]
    return [Requirement(r) for r in reqs if not r.startswith("proxytta-edge")]


def test_every_dependency_range_has_an_upper_bound():
    unbounded = [str(r) for r in _requirements() if not any(s.operator in ("<", "<=", "==", "~=") for s in r.specifier)]
    assert unbounded == []


def test_the_tested_versions_lie_inside_the_ranges():
    outside = []
    for r in _requirements():
        try:
            version = metadata.version(r.name)
        except metadata.PackageNotFoundError:
            continue  # an extra this environment does not install
        if not r.specifier.contains(version, prereleases=True):
            outside.append(f"{r.name} {version} not in {r.specifier}")
    assert outside == []
