"""The twin's ROS-free runtime: what the node runs, without rclpy.

* :mod:`dea_twin.runtime.parameters` — the node's parameters as one table, with
  the pure rules (type coercion, ranges) that the node applies.
* :mod:`dea_twin.runtime.stop` — Ctrl-C / SIGTERM as an event, set from a watcher
  thread so that a signal never deadlocks the thread it interrupts.
"""
