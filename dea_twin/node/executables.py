"""The ROS executables of the colcon-built package: ``ros2 run dea_twin EXE`` = ``dea-twin CMD``.

:data:`EXECUTABLES` is the one table: ``setup.py`` reads it (without importing the
package) to install one console script per entry into ``lib/dea_twin/`` when colcon
builds the package; ``pip install .`` installs only ``dea-twin``. Each script runs
the ``dea-twin`` subcommand of the same meaning with the rest of the command line,
so ``ros2 run dea_twin twin_node --ros-args -r __ns:=/dea1`` is
``dea-twin node --ros-args -r __ns:=/dea1``. Keep this module free of imports
beyond the standard library: ``setup.py`` executes it.
"""
import sys

#: executable in lib/dea_twin/ -> `dea-twin` subcommand
EXECUTABLES = {
    "twin_node": "node",
    "driver": "drive",
    "recorder": "record",
    "player": "play",
    # the controller node (`dea-twin control`) goes here as "controller": "control"
}


def run(executable: str, argv=None) -> int:
    """Run `executable`'s subcommand with `argv` (default: this process's arguments)."""
    from dea_twin.cli import main
    args = sys.argv[1:] if argv is None else list(argv)
    return main([EXECUTABLES[executable], *args])


def _entry(executable: str):
    def entry() -> int:
        return run(executable)
    entry.__name__ = executable
    entry.__doc__ = f"``ros2 run dea_twin {executable}`` = ``dea-twin {EXECUTABLES[executable]}``."
    return entry


for _name in EXECUTABLES:
    globals()[_name] = _entry(_name)
