"""Moved to :mod:`dea_twin.runtime.sinks` (ROS-free); this name is kept for old imports."""
from ..runtime.sinks import *  # noqa: F401,F403
from ..runtime.sinks import __all__  # noqa: F401
