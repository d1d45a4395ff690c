"""The physics, reference and offline tools never import ROS."""
import pkgutil
import subprocess
import sys

import dea_twin


def test_no_rclpy_outside_the_node_layer():
    mods = [m.name for m in pkgutil.walk_packages(dea_twin.__path__, "dea_twin.")
            if not m.name.startswith("dea_twin.node") and m.name != "dea_twin.__main__"]
    code = ("import importlib, sys\n"
            f"for m in {mods!r}: importlib.import_module(m)\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosidl_runtime_py')]\n"
            "assert not bad, bad\n"
            "print(len(sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "dea_twin.model" in mods and "dea_twin.integrate" in mods
