"""Moved to :mod:`dea_twin.runtime.engine` (ROS-free); this name is kept for old imports."""
from ..runtime.engine import *  # noqa: F401,F403
from ..runtime.engine import __all__  # noqa: F401
