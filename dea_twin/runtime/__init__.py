"""The twin's ROS-free runtime: what the node runs, without rclpy.

* :mod:`dea_twin.runtime.parameters` — the node's parameters as one table, with
  the pure rules (type coercion, ranges) that the node applies.
* the node's rules, which tests call without ROS: :mod:`~dea_twin.runtime.policy`
  (configuration, live parameter changes, service replies), :mod:`~dea_twin.runtime.shape`
  (single twin or bank), :mod:`~dea_twin.runtime.commands` (verdicts and counters),
  :mod:`~dea_twin.runtime.qos` (every topic's QoS) and :mod:`~dea_twin.runtime.report`
  (the ``/diagnostics`` array).
* :mod:`dea_twin.runtime.stop` — Ctrl-C / SIGTERM as an event, set from a watcher
  thread so that a signal never deadlocks the thread it interrupts.
"""
