"""What `pip install .` ships: every module and data file of ``dea_twin/`` and the command.

The test suite runs against the checkout installed in editable mode (README's test
command): one copy of the code, so the numba kernels compile once for the test process and
for every ``dea-twin`` process it starts. What a wheel would hold is checked here from
pyproject's own rules (setuptools' package discovery and package data) against the files git
tracks, so a new subpackage or data file that the wheel would leave out fails here.
"""
from __future__ import annotations

import fnmatch
import subprocess
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _tracked() -> list[str]:
    out = subprocess.run(["git", "ls-files", "dea_twin"], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.split()
    return [p for p in out if (ROOT / p).exists()]


def _config() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _packages() -> set[str]:
    """The packages setuptools finds with pyproject's include patterns."""
    from setuptools import find_packages
    inc = _config()["tool"]["setuptools"]["packages"]["find"]["include"]
    return set(find_packages(str(ROOT), include=inc))


def test_every_module_is_in_a_package_the_wheel_takes():
    pkgs = _packages()
    for path in _tracked():
        if path.endswith(".py"):
            pkg = str(Path(path).parent).replace("/", ".")
            assert pkg in pkgs, f"{path}: its folder is not a package the wheel takes " \
                                "(an __init__.py missing, or pyproject's packages.find)"


def test_every_data_file_is_package_data():
    data = _config()["tool"]["setuptools"]["package-data"]
    pkgs = _packages()
    for path in _tracked():
        if path.endswith(".py"):
            continue
        pkg, name = str(Path(path).parent).replace("/", "."), Path(path).name
        assert pkg in pkgs, f"{path}: not in a package"
        assert any(fnmatch.fnmatch(name, g) for g in data.get(pkg, []) + data.get("*", [])), \
            f"{path}: not in pyproject's package-data, so the wheel would leave it out"


def test_the_command_is_the_cli_main():
    from dea_twin import cli
    assert _config()["project"]["scripts"]["dea-twin"] == "dea_twin.cli:main"
    assert callable(cli.main)
