"""The ROS 2 layer of the twin: the only subpackage that imports rclpy.

Importing this package does not import rclpy; the modules do:

* :mod:`dea_twin.node.twin_node` — :class:`DeaTwinNode`, the managed twin node;
  :mod:`dea_twin.node.process` runs it (``dea-twin node``, ``python -m dea_twin.node``);
* the integration thread and the observer (sink) interface are ROS-free and live in
  :mod:`dea_twin.runtime` (:mod:`~dea_twin.runtime.engine`, :mod:`~dea_twin.runtime.sinks`);
* :mod:`dea_twin.node.driver` — ``dea-twin drive``, a waveform publisher;
* :mod:`dea_twin.node.demo` — ``dea-twin demo``;
* :mod:`dea_twin.node.commands` — the CLI subcommands.

The interface (topics, services, parameters, QoS) is documented in ``msgs_doc/node.md``.
"""
