"""Live Foxglove connection for the twin node (ROS-free): see :class:`FoxgloveSink`."""
from .sink import FoxgloveSink, FoxgloveStatus

__all__ = ["FoxgloveSink", "FoxgloveStatus"]
