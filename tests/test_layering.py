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


def test_nothing_ros_free_reaches_up_into_node_or_cli():
    """Modules outside ``dea_twin/node`` import neither it nor ``dea_twin.cli`` (only the
    entry point does): command modules share ``dea_twin.cli_support`` instead."""
    import ast
    from pathlib import Path
    root = Path(dea_twin.__file__).parent
    bad = []
    for path in root.rglob("*.py"):
        rel = path.relative_to(root)
        if rel.parts[0] == "node" or rel.name in ("cli.py", "__main__.py"):
            continue
        pkg = ["dea_twin", *rel.parts[:-1]]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = pkg[:len(pkg) - node.level + 1] if node.level else []
                mod = ".".join(base + ([node.module] if node.module else []))
                names = [mod + "." + a.name for a in node.names] if not node.module or node.level else [mod]
                targets = [mod, *names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            for t in targets:
                if t in ("dea_twin.cli",) or t.startswith(("dea_twin.cli.", "dea_twin.node")):
                    bad.append(f"{rel}: imports {t}")
    assert not bad, bad
