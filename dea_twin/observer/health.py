"""Filter health as pure functions: NIS window against χ² bounds, measurement age, mismatch status.

A consistent filter's normalised innovation squared (NIS = ν²/S of a scalar
measurement) is χ²-distributed with one degree of freedom, so the mean of `W`
independent values is χ²_W / W. The window mean is compared with the two-sided
bounds of that distribution; a *consistent excess* (the window mean above the
upper bound) is what the model-mismatch status reports:

====== ================================================================
OK     window mean <= upper bound at ``warn_alpha`` (or window not full)
WARN   window mean >  upper bound at ``warn_alpha``
ERROR  window mean >  upper bound at ``error_alpha`` (stays ERROR until the
       mean is back under the WARN bound)
====== ================================================================

Each NIS entering the window is clipped at the gate of the filter, so a single
wild measurement (refused by the gate anyway) moves the mean by at most
gate/W. Values are the NIS computed when a measurement was first processed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = ["OK", "WARN", "ERROR", "LEVEL_NAMES", "MismatchState", "nis_bounds", "window_mean",
           "mismatch_step", "measurement_age_s"]

OK, WARN, ERROR = 0, 1, 2
LEVEL_NAMES = ("OK", "WARN", "ERROR")


@lru_cache(maxsize=64)
def nis_bounds(window: int, alpha: float, dof: int = 1) -> tuple[float, float]:
    """Two-sided (1 − `alpha`) bounds of the mean of `window` NIS values (χ²_{window·dof}/window).

    Parameters
    ----------
    window : int
        Number of NIS values averaged (>= 1).
    alpha : float
        Total probability outside the bounds for a consistent filter, in (0, 1).
    dof : int
        Degrees of freedom of one NIS value (1 for a scalar measurement).

    Returns
    -------
    (lower, upper) : tuple of float
    """
    from scipy.stats import chi2
    if not (isinstance(window, int) and window >= 1):
        raise ValueError(f"`window` must be an integer >= 1, got {window!r}")
    if not (0.0 < alpha < 1.0):
        raise ValueError(f"`alpha` must be in (0, 1), got {alpha!r}")
    n = window * dof
    return (float(chi2.ppf(alpha / 2, n)) / window, float(chi2.isf(alpha / 2, n)) / window)


def window_mean(values: np.ndarray) -> float:
    """Mean of the NIS values in the window (NaN for an empty window)."""
    v = np.asarray(values, dtype=np.float64)
    return float(np.sum(v) / v.size) if v.size else math.nan


@dataclass(frozen=True)
class MismatchState:
    """The model-mismatch status after one measurement.

    level : OK, WARN or ERROR
    since_ns : stamp of the measurement at which the status last left OK (None while OK)
    error_since_ns : stamp at which it last became ERROR (None unless ERROR)
    window_mean : mean NIS of the window (NaN until it is full)
    """

    level: int = OK
    since_ns: int | None = None
    error_since_ns: int | None = None
    window_mean: float = math.nan

    @property
    def name(self) -> str:
        return LEVEL_NAMES[self.level]


def mismatch_step(state: MismatchState, mean: float, n_in_window: int, window: int,
                  stamp_ns: int, *, warn_alpha: float, error_alpha: float) -> MismatchState:
    """The status after a measurement stamped `stamp_ns` left the window mean at `mean`.

    Nothing is decided until the window holds `window` values. ERROR is left
    only when the mean falls back under the WARN bound.
    """
    if n_in_window < window or not math.isfinite(mean):
        return MismatchState(state.level, state.since_ns, state.error_since_ns, math.nan)
    warn_hi = nis_bounds(window, warn_alpha)[1]
    err_hi = nis_bounds(window, error_alpha)[1]
    if mean > err_hi or (state.level == ERROR and mean > warn_hi):
        level = ERROR
    elif mean > warn_hi:
        level = WARN
    else:
        level = OK
    since = None if level == OK else (state.since_ns if state.level != OK else stamp_ns)
    err_since = (None if level != ERROR
                 else (state.error_since_ns if state.level == ERROR else stamp_ns))
    return MismatchState(level, since, err_since, mean)


def measurement_age_s(now_ns: int, last_stamp_ns: int | None) -> float:
    """Seconds since the newest measurement stamp taken (inf when none yet)."""
    if last_stamp_ns is None:
        return math.inf
    return (int(now_ns) - int(last_stamp_ns)) * 1e-9
