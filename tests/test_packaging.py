"""Packaging: ranges in pyproject.toml, the tested versions in constraints.txt (issue 17).

pyproject.toml is a library's metadata: every dependency has a lower bound and none an exact
pin, so `pip install adafuse` keeps a torch the user already has. constraints.txt holds the exact
versions that were tested, and `make venv` installs with it.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from packaging.requirements import InvalidRequirement, Requirement
from packaging.utils import canonicalize_name

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = ROOT / "pyproject.toml"
CONSTRAINTS = ROOT / "constraints.txt"
MAKEFILE = ROOT / "Makefile"

LOWER_BOUND_OPERATORS = {">=", ">", "~="}
EXACT_OPERATORS = {"==", "==="}


def _project() -> dict:
    return tomllib.loads(PYPROJECT.read_text())["project"]


def _requirements() -> list[tuple[str, Requirement]]:
    """(where, requirement) for the dependencies and every optional extra."""
    project = _project()
    groups = {"dependencies": project.get("dependencies", [])}
    for extra, reqs in project.get("optional-dependencies", {}).items():
        groups[f"optional-dependencies.{extra}"] = reqs
    return [(where, Requirement(line)) for where, reqs in groups.items() for line in reqs]


def _is_exact(spec) -> bool:
    return spec.operator in EXACT_OPERATORS and not spec.version.endswith(".*")


def _constraints() -> dict[str, Requirement]:
    pins: dict[str, Requirement] = {}
    for number, raw in enumerate(CONSTRAINTS.read_text().splitlines(), 1):
        line = raw.split(" #", 1)[0].strip()
        if not line or line.startswith("#"):
            continue
        try:
            req = Requirement(line)
        except InvalidRequirement as err:
            pytest.fail(f"constraints.txt:{number}: {raw!r} is not a requirement ({err})")
        name = canonicalize_name(req.name)
        assert name not in pins, f"constraints.txt:{number}: {req.name} is listed twice"
        pins[name] = req
    return pins


def test_pyproject_lists_torch_and_torchvision():
    names = {canonicalize_name(req.name) for _, req in _requirements()}
    assert {"torch", "torchvision"} <= names


@pytest.mark.parametrize("package", ["torch", "torchvision"])
def test_torch_and_torchvision_are_not_pinned_exactly(package):
    for where, req in _requirements():
        if canonicalize_name(req.name) == package:
            exact = [str(s) for s in req.specifier if s.operator in EXACT_OPERATORS]
            assert not exact, (
                f"pyproject.toml {where}: {req} pins {package} ({', '.join(exact)}); state a "
                "range there and put the tested version in constraints.txt")


def test_every_dependency_has_a_lower_bound_and_no_exact_pin():
    for where, req in _requirements():
        assert req.url is None, f"pyproject.toml {where}: {req} is a direct reference"
        assert any(s.operator in LOWER_BOUND_OPERATORS for s in req.specifier), (
            f"pyproject.toml {where}: {req} has no lower bound (>=, > or ~=)")
        assert not any(_is_exact(s) for s in req.specifier), (
            f"pyproject.toml {where}: {req} is an exact pin; the tested version belongs in "
            "constraints.txt")


def _stamp_rule() -> tuple[str, list[str]]:
    """Prerequisites and recipe lines of the Makefile's $(STAMP) rule (what `make venv` runs)."""
    text = MAKEFILE.read_text()
    match = re.search(r"^\$\(STAMP\)\s*:(?P<prereqs>[^\n]*)\n(?P<recipe>(?:\t[^\n]*\n?)+)",
                      text, flags=re.M)
    assert match, "Makefile: no $(STAMP) rule"
    assert re.search(r"^venv\s*:.*\$\(STAMP\)", text, flags=re.M), "venv no longer builds $(STAMP)"
    return match["prereqs"], match["recipe"].splitlines()


def test_make_venv_installs_with_the_constraints_file():
    prereqs, recipe = _stamp_rule()
    installs = [line for line in recipe if re.search(r"pip\s+install\b.*\s-e\s", line)]
    assert installs, "Makefile: the $(STAMP) rule no longer runs pip install -e"
    for line in installs:
        assert re.search(r"\s(-c|--constraint)(\s+|=)constraints\.txt(\s|$)", line), (
            f"Makefile: {line.strip()!r} does not install with -c constraints.txt")
    assert "constraints.txt" in prereqs.split(), (
        "Makefile: $(STAMP) does not depend on constraints.txt, so editing it rebuilds nothing")


@pytest.mark.parametrize("package", ["torch", "torchvision"])
def test_constraints_pin_torch_and_torchvision_exactly(package):
    pins = _constraints()
    assert package in pins, f"constraints.txt does not list {package}"
    specs = list(pins[package].specifier)
    assert len(specs) == 1 and _is_exact(specs[0]), (
        f"constraints.txt: {pins[package]} is not an exact pin ({package}==X.Y.Z)")


def test_constraints_are_exact_and_cover_and_satisfy_pyproject():
    pins = _constraints()
    for req in pins.values():
        specs = list(req.specifier)
        assert len(specs) == 1 and _is_exact(specs[0]), (
            f"constraints.txt: {req} is not an exact pin (name==version)")
    for where, req in _requirements():
        name = canonicalize_name(req.name)
        assert name in pins, (
            f"constraints.txt misses {req.name} (pyproject.toml {where}); regenerate it from "
            "`pip freeze --exclude-editable` of a fresh `make venv`")
        version = next(iter(pins[name].specifier)).version
        assert req.specifier.contains(version, prereleases=True), (
            f"constraints.txt: {pins[name]} is outside pyproject.toml's {req} ({where})")


def test_python_dash_m_adafuse_runs_the_same_command_line():
    done = subprocess.run(
        [sys.executable, "-m", "adafuse", "synth", "--help"],
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: adafuse synth")
    refused = subprocess.run(
        [sys.executable, "-m", "adafuse", "no-such-command"],
        capture_output=True, text=True, timeout=120,
    )
    assert refused.returncode == 2
    assert "invalid choice" in refused.stderr
