"""One rule for every command that writes a file: missing parent folders are created.

A folder that cannot be made (a file in its place) is one error line naming the option,
exit status 2. ``record -o`` is checked in test_bag_ros.py, the demos' ``--out`` in
their own tests.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "dea_twin"]
BAG = str(ROOT / "bags" / "step_3kv.mcap")

#: (arguments with {out} for the output path below a missing folder, the file it writes)
CASES = {
    "simulate": (["simulate", "--duration", "0.5", "--out", "{out}"], "sim.csv"),
    "view": (["view", BAG, "-o", "{out}"], "views.rrd"),
    "bag recover": (["bag", "recover", BAG, "{out}"], "fixed.mcap"),
    "tensile": (["tensile", "--history", "cycle:max=2,rate=0.5", "--out", "{out}"], "pred.csv"),
}


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + args, cwd=cwd, capture_output=True, text=True, timeout=180)


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_missing_output_folder_is_created(name, tmp_path):
    args, fname = CASES[name]
    out = Path("new") / "nested" / fname          # relative to the command's folder
    r = _run([a.replace("{out}", str(out)) for a in args], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / out).is_file() and (tmp_path / out).stat().st_size > 0


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_file_in_place_of_the_folder_is_one_line(name, tmp_path):
    args, fname = CASES[name]
    (tmp_path / "taken").write_text("")
    out = Path("taken") / fname
    r = _run([a.replace("{out}", str(out)) for a in args], tmp_path)
    assert r.returncode == 2, r.stderr[-3000:]
    errors = [ln for ln in r.stderr.splitlines() if ": error:" in ln]
    assert len(errors) == 1 and "cannot create the folder" in errors[0], r.stderr
    assert "Traceback" not in r.stderr
