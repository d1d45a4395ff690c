"""The colcon (ament_python) side of the package; pyproject.toml stays the pip side.

``pip install .`` builds from pyproject.toml and installs what it says (the
``dea-twin`` command, the ``dea_twin`` package and its presets): this file adds
nothing then. ``colcon build`` sets ``COLCON=1`` for the processes it starts
(package introspection included) and runs this file directly; it then adds what an
ament_python package installs beside the Python package: the ament index marker,
``package.xml``, the presets and example parameter files under ``share/dea_twin/``,
and one executable per :data:`dea_twin.node.executables.EXECUTABLES` entry, which
``setup.cfg`` sends to ``lib/dea_twin/`` (where ``ros2 run`` looks).
"""
import os
import runpy
from glob import glob

from setuptools import setup
from setuptools.dist import Distribution

PACKAGE = "dea_twin"
HERE = os.path.dirname(os.path.abspath(__file__))


def _rel(pattern: str) -> list:
    return sorted(os.path.relpath(p, HERE) for p in glob(os.path.join(HERE, pattern)))


class AmentDistribution(Distribution):
    """pyproject.toml's distribution plus the ament_python parts.

    Both changes have to follow pyproject.toml, which setuptools applies while it
    reads the configuration files: its ``[project.scripts]`` replaces any
    ``entry_points`` given to :func:`setup`, and colcon reads the configured
    distribution back with ``ast.literal_eval``, which cannot take the
    ``SpecifierSet`` that ``requires-python`` becomes (so it is turned back into
    the string it was written as).
    """

    def parse_config_files(self, *args, **kwargs):
        super().parse_config_files(*args, **kwargs)
        exes = runpy.run_path(os.path.join(HERE, PACKAGE, "node", "executables.py"))["EXECUTABLES"]
        self.entry_points = dict(self.entry_points or {})
        self.entry_points["console_scripts"] = [
            *self.entry_points.get("console_scripts", []),
            *(f"{exe} = {PACKAGE}.node.executables:{exe}" for exe in exes)]
        for obj in (self, self.metadata):
            if getattr(obj, "python_requires", None) is not None:
                obj.python_requires = str(obj.python_requires)


def ament_extras() -> dict:
    return {
        "distclass": AmentDistribution,
        "data_files": [
            ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
            (f"share/{PACKAGE}", ["package.xml"]),
            (f"share/{PACKAGE}/presets", _rel(f"{PACKAGE}/presets/*.toml")),
            (f"share/{PACKAGE}/config", _rel("resource/config/*.yaml")),
        ],
    }


setup(**(ament_extras() if os.environ.get("COLCON") == "1" else {}))
