"""dea_twin: a digital twin of a viscoelastic dielectric elastomer actuator.

The ROS-free public API: the model (:mod:`dea_twin.model`), presets and
parameter files (:mod:`dea_twin.config`), the fixed-step integrator
(:mod:`dea_twin.integrate`), waveforms (:mod:`dea_twin.signals`), the scipy
reference (:mod:`dea_twin.reference`) and offline simulation
(:mod:`dea_twin.simulate`). Only :mod:`dea_twin.node` imports rclpy.
"""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("dea-twin")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"

from .jitcache import ensure_cache_dir as _ensure_cache_dir

_ensure_cache_dir()   # a writable numba cache even for a read-only install (jitcache.py)
