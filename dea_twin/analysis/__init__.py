"""Dynamic stability analysis of the twin (ROS-free).

* :mod:`.metrics` — loop and response metrics on one period of samples;
* :mod:`.shooting` — periodic orbits by Newton shooting, Floquet multipliers;
* :mod:`.sweep` — the per-frequency analysis and the frequency sweep;
* :mod:`.statics` — the relaxed voltage–stretch curve, pull-in, Gent lock;
* :mod:`.dmap` — frequency × amplitude maps on Dask;
* :mod:`.commands` — ``dea-twin sweep | statics | map``.
"""
from .metrics import loop_area, loop_width_at, peak_to_peak, phase_lag_deg
from .shooting import (VERDICT_NOT_CONVERGED, VERDICT_STABLE, VERDICT_UNSTABLE, VERDICTS,
                       FlowError, PeriodicOrbit, monodromy_fd, shoot)
from .statics import StaticCurve, static_curve, voltage_at_stretch
from .sweep import (METRIC_KEYS, PAPER_FREQS_HZ, FrequencyResult, analyse_frequency,
                    steps_per_period, sweep)

__all__ = ["loop_area", "loop_width_at", "peak_to_peak", "phase_lag_deg", "VERDICTS",
           "VERDICT_STABLE", "VERDICT_UNSTABLE", "VERDICT_NOT_CONVERGED", "FlowError",
           "PeriodicOrbit", "monodromy_fd", "shoot", "StaticCurve", "static_curve",
           "voltage_at_stretch", "METRIC_KEYS", "PAPER_FREQS_HZ", "FrequencyResult",
           "analyse_frequency", "steps_per_period", "sweep"]
