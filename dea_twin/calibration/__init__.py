"""Calibration: the KV-GM law in uniaxial kinematics, and fitting it to a user's data.

* :mod:`.tensile` — the same material law as the membrane, for a quasi-static
  uniaxial tensile test (compiled forward model, scipy reference, history specs);
* :mod:`.data` — reading tensile CSVs, actuator CSVs and bags, units from column names;
* :mod:`.fit` — bounded log-space least squares, covariance, identifiability, bootstrap;
* :mod:`.report` — ``fitted.toml``, ``report.json``, the summary table and the plots;
* :mod:`.commands` — ``dea-twin tensile`` and ``dea-twin fit``.

No ROS is imported here.
"""
