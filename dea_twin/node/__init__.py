"""The ROS 2 layer of the twin: the only subpackage that imports rclpy.

Importing this package does not import rclpy; the modules do:

* :mod:`dea_twin.node.twin_node` — :class:`DeaTwinNode`, the managed twin node,
  and :func:`run_node` (``dea-twin node``, ``python -m dea_twin.node``);
* :mod:`dea_twin.node.engine` — the integration thread (ROS-free);
* :mod:`dea_twin.node.sinks` — the observer interface through which recorders
  and viewers receive what the node sees and does (ROS-free);
* :mod:`dea_twin.node.driver` — ``dea-twin drive``, a waveform publisher;
* :mod:`dea_twin.node.demo` — ``dea-twin demo``;
* :mod:`dea_twin.node.commands` — the CLI subcommands.

The interface (topics, services, parameters, QoS) is documented in ``msgs_doc/node.md``.
"""
