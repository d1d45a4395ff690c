"""The baseline code of a benchmark: the package as of a git revision, imported beside this tree's.

``load(rev)`` extracts ``dea_twin/`` of `rev` (``git archive``) once into
``$TMPDIR/dea_twin_baselines/<sha>/`` and imports it as the package ``dea_twin_<sha>``: its
modules import each other relatively, so they run as they were at `rev`, beside the current
ones. numba caches the baseline's kernels there (its first run compiles them, outside
any timed span). ``export_tree`` gives a revision as plain files, which
``bench/bench_bank_node.py`` and ``bench/bench_cold_start.py`` put first on a node
process's PYTHONPATH.
"""
from __future__ import annotations

import importlib
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: The kernels before issue 27's changes (the tree this work started from).
REV = "7aecb08"


def export_tree(rev: str, into: str) -> Path:
    """`rev` of this repository as plain files: ``<into>/tree/dea_twin/...``."""
    dest = Path(into) / "tree"
    dest.mkdir()
    arch = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "dea_twin"],
                          check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=arch, check=True)
    return dest


def load(rev: str = REV):
    """The package ``dea_twin`` of `rev` as a module named ``dea_twin_<sha>``."""
    r = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short=7", f"{rev}^{{commit}}"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"bench: error: cannot find the baseline revision {rev!r} in {ROOT} "
                 "(a git checkout with its history is needed)")
    sha = r.stdout.strip()
    name = f"dea_twin_{sha}"
    top = Path(tempfile.gettempdir()) / "dea_twin_baselines" / sha
    if not (top / name / "__init__.py").is_file():
        part = top.with_name(sha + ".part")
        shutil.rmtree(part, ignore_errors=True)
        part.mkdir(parents=True)
        (export_tree(sha, str(part)) / "dea_twin").rename(part / name)
        shutil.rmtree(part / "tree")
        shutil.rmtree(top, ignore_errors=True)
        part.rename(top)
    if str(top) not in sys.path:
        sys.path.insert(0, str(top))
    return importlib.import_module(name)


def module(rev: str, dotted: str):
    """A module of the baseline package, e.g. ``module(REV, "bank.kernel")``."""
    return importlib.import_module(f"{load(rev).__name__}.{dotted}")
