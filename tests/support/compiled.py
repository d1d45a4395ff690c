"""The one switch under which the numba tests do not run: ``DEA_TWIN_DISABLE_NUMBA=1``.

numba is a required dependency: where it is installed but broken, the package falls back to
plain Python, and the tests that compare the two must fail (``test_integrate`` checks that
the compiled kernels are in use), not skip. Only a run that turns them off on purpose skips.
"""
from __future__ import annotations

import os

import pytest

__all__ = ["NUMBA_OFF", "needs_numba"]

NUMBA_OFF = os.environ.get("DEA_TWIN_DISABLE_NUMBA", "") == "1"
needs_numba = pytest.mark.skipif(NUMBA_OFF, reason="DEA_TWIN_DISABLE_NUMBA=1 turns the "
                                 "compiled kernels off for this run")
