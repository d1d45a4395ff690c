"""Rerun views of the twin: live from the node, and after the fact from a bag.

Nothing here imports rclpy. The submodules are

* :mod:`dea_twin.viz.blueprint` – entity paths and the default blueprint;
* :mod:`dea_twin.viz.cycles` – excitation period detection, cycle boundaries,
  stroboscopic points and the windows the 2-D views show (numpy only);
* :mod:`dea_twin.viz.sink` – :class:`RerunSink`, the non-blocking live sink, and
  :func:`open_recording`, which attaches the chosen Rerun sinks to a stream;
* :mod:`dea_twin.viz.writer` – the Rerun calls shared by both (one entity layout);
* :mod:`dea_twin.viz.axes` – data boxes, ticks and labels of the 2-D views (numpy only);
* :mod:`dea_twin.viz.node_sink` – :class:`RerunNodeSink`, the adapter to the node's
  observer interface (:mod:`dea_twin.runtime.sinks`);
* :mod:`dea_twin.viz.bagview` – reading an MCAP bag and logging it in columns;
* :mod:`dea_twin.viz.screenshot` – a PNG of a recording's views from Rerun's web
  viewer in headless Chromium (standard library DevTools client);
* :mod:`dea_twin.viz.commands` – the ``dea-twin view`` and ``dea-twin screenshot`` subcommands.

The names below are loaded on first use, so that ``import dea_twin.viz`` (and the
command line) stay cheap and do not import rerun.
"""
from __future__ import annotations

import importlib

__all__ = ["RerunSink", "RerunNodeSink", "SinkOptions", "open_recording", "EntityPaths", "default_blueprint",
           "detect_period", "PeriodEstimate", "PeriodDetector", "read_bag", "read_bank", "log_bag",
           "bag_to_rrd"]

_LAZY = {
    "RerunSink": "sink", "SinkOptions": "sink", "open_recording": "sink",
    "RerunNodeSink": "node_sink",
    "EntityPaths": "blueprint", "default_blueprint": "blueprint",
    "detect_period": "cycles", "PeriodEstimate": "cycles", "PeriodDetector": "cycles",
    "read_bag": "bagview", "read_bank": "bagview", "log_bag": "bagview", "bag_to_rrd": "bagview",
}


def __getattr__(name: str):
    try:
        module = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'dea_twin.viz' has no attribute {name!r}") from None
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
