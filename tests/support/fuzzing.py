"""Hypothesis settings of the fuzz tests: derandomized, bounded, scaled for long runs.

``DEA_TWIN_FUZZ=nightly`` multiplies every example count by 20 (``DEA_TWIN_FUZZ_SCALE=N``
by N); see msgs_doc/reliability.md.
"""
from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

__all__ = ["fuzz", "fuzz_scale"]


def fuzz_scale() -> int:
    """Multiplier of the example counts: 1 in CI, 20 with DEA_TWIN_FUZZ=nightly."""
    if os.environ.get("DEA_TWIN_FUZZ_SCALE"):
        return max(1, int(os.environ["DEA_TWIN_FUZZ_SCALE"]))
    return 20 if os.environ.get("DEA_TWIN_FUZZ") == "nightly" else 1


def fuzz(n: int, **kw):
    """Hypothesis settings: derandomized, no database, no deadline, `n` examples (scaled)."""
    return settings(max_examples=n * fuzz_scale(), derandomize=True, database=None,
                    deadline=None, print_blob=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                           HealthCheck.function_scoped_fixture,
                                           HealthCheck.data_too_large], **kw)
