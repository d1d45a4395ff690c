"""The baseline code of a benchmark: the package as of a git revision, imported beside this tree's.

``load(rev)`` extracts ``dea_twin/`` of `rev` (``git archive``) once into
``$TMPDIR/dea_twin_baselines/<sha>/`` and imports it as the package ``dea_twin_<sha>``: its
modules import each other relatively, so they run as they were at `rev`, beside the current
ones. numba caches the baseline's kernels there (its first run compiles them, outside
any timed span). ``bench/bench_bank_node.py`` and ``bench/bench_cold_start.py`` take their
baselines the same way, with ``git archive``.
"""
from __future__ import annotations

import importlib
import io
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: The kernels before issue 27's changes (the tree this work started from).
REV = "7aecb08"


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
        data = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", sha, "dea_twin"],
                              capture_output=True, check=True).stdout
        part = top.with_name(sha + ".part")
        shutil.rmtree(part, ignore_errors=True)
        part.mkdir(parents=True)
        with tarfile.open(fileobj=io.BytesIO(data)) as tf:
            tf.extractall(part, filter="data")
        (part / "dea_twin").rename(part / name)
        shutil.rmtree(top, ignore_errors=True)
        part.rename(top)
    if str(top) not in sys.path:
        sys.path.insert(0, str(top))
    return importlib.import_module(name)


def module(rev: str, dotted: str):
    """A module of the baseline package, e.g. ``module(REV, "bank.kernel")``."""
    return importlib.import_module(f"{load(rev).__name__}.{dotted}")
