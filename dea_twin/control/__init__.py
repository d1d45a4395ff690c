"""Control: the voltage for a wanted stretch (model inversion) and a closed-loop controller.

* :mod:`.reference` — target stretches with analytic derivatives: smoothing, lead-in,
  live set-points (pure);
* :mod:`.plan` — the exact inversion of eq. (1)/(2) along a target, statuses per
  interval, the ``t,U`` plan file (pure);
* :mod:`.law` — the feedforward + PI law with anti-windup, one tick at a time (pure);
* :mod:`dea_twin.node.control_node` — the rclpy controller node (``dea-twin control``), in
  the node layer with the project's other rclpy code.
"""
