"""The reliability scripts of bench/reliability/, loaded as modules for the tests that run them."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

__all__ = ["load_script"]

DIR = Path(__file__).resolve().parents[2] / "bench" / "reliability"


def load_script(name: str):
    """``bench/reliability/<name>.py`` as a module (its folder on sys.path for its helpers)."""
    if str(DIR) not in sys.path:
        sys.path.insert(0, str(DIR))
    spec = importlib.util.spec_from_file_location(f"reliability_{name}", DIR / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
